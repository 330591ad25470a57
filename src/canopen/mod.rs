//! CANopen (CiA 301) master/slave subset and the CiA 402 drive profile.
