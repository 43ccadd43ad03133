//! The onboard daemon (`ganpd run`): drivers around the sans-IO core.

pub mod link;
