//! The V4L2 camera backend (behind the `v4l2` cargo feature).
