//! Geometry on meshes and point sets: exact surface geodesics ([`geodesic`]), the 6D
//! rotation representation ([`rotation`]) and the exact minimum enclosing sphere
//! ([`sphere`]).

pub mod geodesic;
pub mod kdtree;
pub mod rng;
pub mod rotation;
pub mod sphere;
