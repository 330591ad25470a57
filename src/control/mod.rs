//! Control math: plant models, ZOH discretisation, LQR, Thiran, sliding surfaces,
//! DSMC laws, actuator-side compensators, multirate estimator. Pure: no I/O, no threads.

pub mod actuator;
pub mod band;
pub mod discretize;
pub mod error;
pub mod estimator;
pub mod law;
pub mod limits;
pub mod lqr;
pub mod model;
pub mod playout;
pub mod ppc;
pub mod predictor;
pub mod surface;
pub mod thiran;
