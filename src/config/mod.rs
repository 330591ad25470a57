//! TOML configuration shared by the simulator and the daemons, validated key by key.
