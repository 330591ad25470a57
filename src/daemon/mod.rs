//! The daemons: thin I/O shells around the control core (plant emulator, controller, gateway).
