//! Geometry on meshes: exact surface geodesics ([`geodesic`]).

pub mod geodesic;
