"""The URScript control program the UR driver sends on the secondary interface (port 30002).

It runs on the controller and turns RTDE input registers into motion, with the register layout of
ur_rtde's control script, so the same controller setup serves both:

- ``input_int_register_0`` — the command word: 0 none, 9 speedj, 15 speed stop, 255 stop script;
- ``input_double_register_0..5`` — the joint velocities (rad/s) of speedj;
  ``input_double_register_6`` — its acceleration (rad/s²), ``_7`` — the time each speedj call
  lasts (one controller cycle); for speed stop ``input_double_register_0`` is the deceleration;
- ``output_int_register_0`` — 1 ready (also while speedj streams), 2 done (speed stop), 0 stopped.

Every command the daemon sends writes ``input_int_register_0``, so the controller's own RTDE
watchdog on that register (``rtde_set_watchdog(..., "stop")``) stops the program — and with it the
speedj thread — if the daemon goes quiet: without it, the last speedj would stay in force.
"""

from __future__ import annotations

NO_COMMAND = 0
SPEEDJ = 9
SPEED_STOP = 15
STOP_SCRIPT = 255

READY, DONE, STOPPED = 1, 2, 0

PROGRAM_NAME = "armm_control"

INPUT_RECIPE = ["input_int_register_0", *(f"input_double_register_{i}" for i in range(8))]

_TEMPLATE = """def armm_control():
  # ARMM joint-velocity streaming over RTDE. Register layout as ur_rtde's rtde_control script.
  rtde_set_watchdog("input_int_register_0", {watchdog_hz:.3f}, "stop")
  global qd = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  global accel = {stop_acceleration:.3f}
  global streaming = False
  thread speed_thread():
    while True:
      speedj(qd, accel, {period:.6f})
    end
  end
  thrd = 0
  write_output_integer_register(0, 1)
  while True:
    cmd = read_input_integer_register(0)
    if cmd == 9:
      j = 0
      while j < 6:
        qd[j] = read_input_float_register(j)
        j = j + 1
      end
      accel = read_input_float_register(6)
      if not streaming:
        thrd = run speed_thread()
        streaming = True
      end
      write_output_integer_register(0, 1)
    elif cmd == 15:
      if streaming:
        kill thrd
        streaming = False
      end
      stopj(read_input_float_register(0))
      write_output_integer_register(0, 2)
    elif cmd == 255:
      break
    else:
      write_output_integer_register(0, 1)
    end
    sync()
  end
  if streaming:
    kill thrd
  end
  stopj({stop_acceleration:.3f})
  write_output_integer_register(0, 0)
end
"""


def control_program(watchdog_hz: float, period_s: float, stop_acceleration: float) -> str:
    """The program text; ``watchdog_hz`` is the least rate at which commands must arrive."""
    if watchdog_hz <= 0 or period_s <= 0 or stop_acceleration <= 0:
        raise ValueError("watchdog rate, period and stop acceleration must be positive")
    return _TEMPLATE.format(watchdog_hz=watchdog_hz, period=period_s, stop_acceleration=stop_acceleration)
