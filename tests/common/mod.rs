pub mod debian;
pub mod peer;
