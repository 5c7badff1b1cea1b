"""Hardware behind one interface per device kind (base.py); never imports the daemon or the simulators."""
