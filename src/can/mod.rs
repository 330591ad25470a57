//! CAN wire format (frames described by `dbc/dsmc.dbc`), SocketCAN sockets with kernel
//! timestamps, and the candump-compatible log.
