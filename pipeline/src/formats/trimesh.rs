//! Meshes pickled as `trimesh.Trimesh` objects (the CAMS release of HOI4D stores its part
//! meshes this way). The pickle is read as data: the vertices and faces are arrays inside
//! the object's state (`_data` → `DataStore` → `data` → `vertices`/`faces`).

use super::access::At;
use super::error::{Error, Result};
use super::mesh::Mesh;
use super::pickle::PickleOptions;

/// Classes a pickled `trimesh.Trimesh` carries. They become plain data objects; none of
/// their code runs. `getattr` appears because trimesh's cache holds a bound method
/// (`DataStore.__hash__`); it is kept as an inert (object, name) pair.
pub const TRIMESH_CLASSES: &[&str] = &[
    "trimesh.base.Trimesh",
    "trimesh.caching.TrackedArray",
    "trimesh.caching.DataStore",
    "trimesh.caching.Cache",
    "trimesh.visual.color.ColorVisuals",
    "trimesh.visual.texture.TextureVisuals",
    "trimesh.ray.ray_triangle.RayMeshIntersector",
    "trimesh.permutate.Permutator",
    "trimesh.proximity.ProximityQuery",
    "__builtin__.getattr",
    "builtins.getattr",
];

/// Pickle options that accept trimesh objects (plus the defaults).
pub fn pickle_options() -> PickleOptions {
    PickleOptions {
        extra_classes: TRIMESH_CLASSES.iter().map(|c| (*c).to_owned()).collect(),
        ..PickleOptions::default()
    }
}

/// The vertices and faces of a pickled `trimesh.Trimesh`, in its stored order.
pub fn mesh(at: &At<'_>) -> Result<Mesh> {
    let data = at.get("_data")?.get("data")?;
    let vertices = data.get("vertices")?.f64_array("V,3")?;
    let faces = data.get("faces")?.i64_array("F,3")?;
    let count = vertices.shape[0];
    let faces = faces
        .data
        .chunks_exact(3)
        .map(|f| {
            let mut tri = [0u32; 3];
            for (slot, &i) in tri.iter_mut().zip(f) {
                *slot = u32::try_from(i).ok().filter(|&i| (i as usize) < count).ok_or_else(|| Error::Unexpected {
                    path: format!("{}._data.data.faces", at.path()),
                    expected: format!("vertex indices below {count}"),
                    found: i.to_string(),
                })?;
            }
            Ok(tri)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Mesh { vertices: vertices.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(), faces })
}
