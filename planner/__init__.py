"""Pure maths of the ARMM planner: numpy in, numpy out; no asyncio, no I/O, no logging on the hot path."""
