"""Who may command the robots: roles and tokens (tokens.py), the one operator in control
(lease.py), the tamper-evident audit log (audit.py), and the guard every HTTP request and
WebSocket passes (guard.py: hosts, origins, body caps, authentication and its slowing).

It knows no System and no service: the composition root (daemon.py) hands the lease what to do
when the operator is absent and feeds the audit log the event stream; the API asks it who is
calling and whether that role may.
"""
