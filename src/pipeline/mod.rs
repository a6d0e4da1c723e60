//! The commands' work as library calls, above every other layer: what `alignsim eval` does
//! with a run folder ([`evaluate`]), so the CLI only parses flags and prints.

pub mod evaluate;
