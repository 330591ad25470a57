//! Real-time helpers: absolute-time periodic timer, SCHED_FIFO, mlockall, CPU affinity.
