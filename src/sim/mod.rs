//! The OdBot 2 simulator of the thesis (chapter 4): scene rendering with the robot's camera
//! model and its default images. The vehicle model, simulated GPS and scenarios plug in here
//! as further modules.

pub mod approach;
pub mod closed_loop;
pub mod gps;
pub mod ideal;
pub mod random;
pub mod render;
pub mod scenario;
pub mod texture;
pub mod vehicle;
pub mod world;
