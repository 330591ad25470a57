//! dsmc-can: discrete-time sliding mode control (DSMC) for feedback loops closed
//! over Linux SocketCAN, after D. H. Shah and A. J. Mehta, *Discrete-Time Sliding
//! Mode Control for Networked Control System*.
//!
//! The crate is layered so that the control laws never see the transport:
//!
//! | module      | what it holds                                                         | I/O? |
//! |-------------|-----------------------------------------------------------------------|------|
//! | [`control`] | plant models, ZOH discretisation, LQR, Thiran, sliding surfaces, laws | no   |
//! | [`net`]     | network delay and loss models, the CAN bus model (shared by simulator and gateway) | no   |
//! | [`closedloop`] | what every runner shares: design, signals, trace rows, tracking wrapper, plant physics | files|
//! | [`sim`]     | offline closed-loop simulator, metrics, sweeps, thesis reproduction   | files|
//! | [`plot`]    | PNG plots (plotters, embedded font)                                   | files|
//! | [`config`]  | TOML configuration with validation                                    | files|
//! | [`can`]     | CAN wire format (DBC-described frames), SocketCAN sockets, candump log | CAN  |
//! | [`canopen`] | CANopen NMT/SDO/SYNC/PDO subset and the CiA 402 drive profile           | CAN  |
//! | [`rt`]      | real-time helpers: absolute-time periodic timer, SCHED_FIFO, mlockall  | OS   |
//! | [`daemon`]  | the plant emulator, controller and gateway daemons                    | CAN  |
//! | [`demo`]    | `dsmc demo`: the daemons on vcan beside the offline simulation        | all  |
//! | [`cli`]     | the `dsmc` command line                                               | all  |

pub mod bench;
pub mod can;
pub mod canopen;
pub mod cli;
pub mod closedloop;
pub mod config;
pub mod control;
pub mod daemon;
pub mod demo;
pub mod net;
pub mod plot;
pub mod rt;
pub mod sim;
