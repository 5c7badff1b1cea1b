"""The public REST + WebSocket interface of API.md, one module per resource."""
