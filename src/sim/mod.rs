//! The hardware-free world: a deterministic kinematic tabletop simulator
//! with a depth camera. It is the sim backend of the drivers and the ground
//! truth the generator is measured against.
//!
//! - [`world`]: static cluttered environment, task objects, the robot rig on the floor;
//! - [`raster`]: z-buffer rasterizer giving depth and body ids per pixel;
//! - [`sensor`]: the depth camera's noise, flying pixels, range and quantisation;
//! - [`preview`]: PNG pictures of rendered frames for people to look at;
//! - [`task`]: task objects, layouts, regions and success predicates (`configs/tasks/`);
//! - [`episode`]: the robot following commands through IK, and the kinematic grasp model;
//! - [`expert`]: scripted experts that solve a task from any valid layout;
//! - [`record`]: an expert run rendered frame by frame into a source bundle.

pub mod episode;
pub mod expert;
pub mod preview;
pub mod raster;
pub mod record;
pub mod sensor;
pub mod task;
pub mod world;

pub use raster::{NO_BODY, RenderTarget, TriangleSoup, render};
pub use sensor::SensorModel;
pub use world::{Body, BodyRole, SimRobot, TableSpec, World, tabletop_environment};
