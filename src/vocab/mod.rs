//! The vocabulary every layer speaks: the eight phase classes and their grammar, seed
//! derivation and named random streams, the RGB-D image buffer, atomic file writes, and the
//! tables of enums a user names by a word.

pub mod choice;
pub mod fsio;
pub mod phase;
pub mod rgbd;
pub mod seed;
