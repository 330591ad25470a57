//! Control math: plant models, ZOH discretisation, LQR, Thiran, sliding surfaces,
//! DSMC laws, actuator-side compensators, multirate estimator. Pure: no I/O, no threads.
