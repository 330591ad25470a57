//! Network models: delay and loss processes, shared by the simulator and the gateway daemon.
