//! Camera backends: the V4L2 device, a recorded video file, and the simulator's renderer.
//! Each delivers RGB frames to the daemon's camera thread; the daemon stamps them.

pub mod v4l2;
