//! Synthesis of one demonstration's physical state: the rapier world ([`sim`]), the scripted
//! demonstrations that drive it ([`script`]), the robot arm's kinematics ([`arm`], posed from
//! the scripted TCP, never simulated) and the depth sensor model applied to rendered views
//! ([`sensor`]).

pub mod arm;
pub mod script;
pub mod sensor;
pub mod sim;
