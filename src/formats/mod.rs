//! On-disk formats, read and written: NumPy's `.npy`/pickle ([`npy`]), H.264 MP4 ([`video`]),
//! alignsim's RH20T-layout episode folders ([`episode`]), real RH20T data ([`rh20t`]) and
//! LeRobot v3.0 datasets ([`lerobot`]). Formats never import the learning side.

pub mod episode;
pub mod lerobot;
pub mod npy;
pub mod rh20t;
pub mod video;
