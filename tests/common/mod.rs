pub mod debian;
pub mod peer;
pub mod pydeps;
pub mod rig;
