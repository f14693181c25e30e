//! Geometry on meshes and point sets: exact surface geodesics ([`geodesic`]), the 6D
//! rotation representation ([`rotation`]), the exact minimum enclosing sphere
//! ([`sphere`]), and meshes as solids ([`solid`]: winding-number inside tests, voxels,
//! MANO's wrist closed; Pen's and the penetration loss's notion of inside).

pub mod geodesic;
pub mod kdtree;
pub mod rng;
pub mod rotation;
pub mod solid;
pub mod sphere;
