"""The services: what the daemon does *with* its devices, over the System that runs them.

A service coordinates devices towards a clinical purpose and is started on request:

- ``catheter``: coil pose + coil current + insertion (a deflection holds the UR10, a job of its own);
- ``registration``: the tracker-to-global transform, from point pairs or by an automatic run of
  the calibration arm (which holds that arm);
- ``telemetry``: the UI-rate sampling and fan-out of everything's latest state.

Each is given the handles and holders it uses — arm handles, a driver, the tracking task, the
event log, the System's job starter, an estop query — never the whole System, and nothing below
imports this package (the import-linter layers contract in pyproject.toml): the System does not
know its services; the composition root (armm_server/daemon.py) builds them and hooks them to it.

What stays below, with the System, is what the arms' control loops themselves depend on, every
cycle or every tracker frame: the tracking task, the registered objects (``objects.py``: every
control step's obstacle inputs, and the records the world publisher writes for the arm
processes), the arms, the planning worker, health, events, the supervised task plumbing. Those
are the devices and their plumbing, not services over them: the System could not run an arm
without them.
"""
