//! Recording sessions on disk: reading (finished or crashed) MCAP files and recovering them.
pub mod inspect;
pub mod recover;
