"""The public REST + WebSocket interface of docs/api.md, one module per resource; errors.py gives
every refusal its one shape."""
