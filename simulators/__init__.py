"""Living stand-ins for the hardware; never import the daemon."""
