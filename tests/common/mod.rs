pub mod debian;
pub mod peer;
pub mod procfs;
pub mod pydeps;
pub mod rig;
