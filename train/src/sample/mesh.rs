//! A mesh of one's own for a trajectory file (`mesh = PATH`, docs/cli.md, "Trajectory
//! files"): OBJ or PLY in metres, one rigid part or two (`part = PATH` with the hinge's
//! `axis` and `pivot` in the base part's frame, as `objects.parquet` stores them), turned
//! into the [`Object`] that prep's objects are, so that ψ, eval and view treat it as theirs.
//!
//! Refused, each with the file and what is wrong: a file that does not read, no faces, a
//! vertex that is not a finite number, a bounding box over [`MAX_EXTENT`] (millimetres, most
//! likely), more vertices than the u16 vertex ids of the tables hold, a hinge axis that is
//! not a direction. A surface that is open or not manifold is not refused: it is named
//! (how many edges are open or shared by more than two faces, or turn one way twice) with
//! what it means ([`OPEN`]): eval tells inside from outside by the generalised winding
//! number, defined on any surface (`pipeline::geometry::solid`).

use crate::data::DataError;
use crate::data::objects::Object;
use pipeline::datasets::Articulation;
use pipeline::formats::mesh::{self, Mesh};
use pipeline::stages::object::ObjectModel;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The widest bounding box (its diagonal, m) a mesh may have: objects held in two hands
/// are well under it; a mesh in millimetres is a thousand times over.
pub const MAX_EXTENT: f64 = 2.0;

/// The most vertices an object may have: vertex ids are u16 in the tables, `u16::MAX`
/// meaning none.
pub const MAX_VERTICES: usize = u16::MAX as usize;

/// What an open or non-manifold surface means for the metrics.
pub const OPEN: &str = "Pen, the penetration rate, V-Contact's inside test and CAMS' physical scores use its \
     generalised winding number (inside where |w| >= 1/2), which closes a hole as its flat cap would; several \
     openings, a rim far from flat or faces turned against the rest make the inside smaller than a closed, \
     consistently oriented surface would give";

/// The hinge of a two-part mesh, in the base part's frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Hinge {
    pub axis: [f64; 3],
    pub pivot: [f64; 3],
}

/// A mesh of one's own as a trajectory file names it: the files (base first) and the hinge.
#[derive(Clone, Debug, PartialEq)]
pub struct OwnMesh {
    pub files: Vec<PathBuf>,
    pub hinge: Option<Hinge>,
}

/// What a generated folder records of a sequence's own mesh: copies of its files inside
/// the folder (content-addressed, so the folder is whole without the originals), the
/// hinge, and whether its surface is closed.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeshRecord {
    /// Relative to the generated folder, base first.
    pub files: Vec<String>,
    pub sha256: Vec<String>,
    /// Where the files were read from.
    pub sources: Vec<PathBuf>,
    pub hinge: Option<Hinge>,
    /// Every part a closed, consistently oriented 2-manifold: Pen can be computed.
    pub closed: bool,
    /// What is open or not manifold, per file (empty when closed).
    pub problems: Vec<String>,
}

pub(crate) fn bad(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Bad { path: path.to_owned(), message: message.into() }
}

/// One part's mesh, read and checked: the fatal problems are errors; the surface's
/// openness is returned as text (None: closed).
pub fn read_part(path: &Path) -> Result<(Mesh, Option<String>), DataError> {
    let mesh = mesh::load(path).map_err(|e| match e {
        pipeline::formats::Error::Io { path, error } => DataError::Io { path, source: error },
        other => bad(path, other.to_string()),
    })?;
    if mesh.faces.is_empty() {
        return Err(bad(
            path,
            format!("no faces ({} vertices): a mesh of triangles or polygons is needed", mesh.vertices.len()),
        ));
    }
    if let Some((k, v)) = mesh.vertices.iter().enumerate().find(|(_, v)| v.iter().any(|c| !c.is_finite())) {
        return Err(bad(path, format!("vertex {k} is not a finite number: {v:?}")));
    }
    if mesh.vertices.len() > MAX_VERTICES {
        return Err(bad(
            path,
            format!("{} vertices; at most {MAX_VERTICES} fit the tables' vertex ids: decimate it", mesh.vertices.len()),
        ));
    }
    let (mut lower, mut upper) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for v in &mesh.vertices {
        for a in 0..3 {
            lower[a] = lower[a].min(v[a]);
            upper[a] = upper[a].max(v[a]);
        }
    }
    let extent = (0..3).map(|a| (upper[a] - lower[a]).powi(2)).sum::<f64>().sqrt();
    if extent > MAX_EXTENT {
        return Err(bad(
            path,
            format!(
                "its bounding box is {extent:.3} across (diagonal), over {MAX_EXTENT} m: the mesh looks like it is in \
                 millimetres; give it in metres (scale it by 0.001)"
            ),
        ));
    }
    let open = surface_problems(&mesh.faces).map(|p| format!("{}: {p}", path.display()));
    Ok((mesh, open))
}

/// What keeps `faces` from being a closed, consistently oriented 2-manifold: every edge in
/// exactly two faces, once in each direction. None when it is one.
pub fn surface_problems(faces: &[[u32; 3]]) -> Option<String> {
    // per undirected edge: uses a→b with a < b, and b→a
    let mut edges: HashMap<(u32, u32), [u32; 2]> = HashMap::with_capacity(faces.len() * 2);
    let mut degenerate = 0usize;
    for f in faces {
        if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
            degenerate += 1;
            continue;
        }
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            let e = edges.entry((a.min(b), a.max(b))).or_default();
            e[usize::from(a > b)] += 1;
        }
    }
    let (mut open, mut shared, mut flipped) = (0usize, 0usize, 0usize);
    for uses in edges.values() {
        match uses[0] + uses[1] {
            1 => open += 1,
            2 if uses[0] != 1 => flipped += 1,
            2 => {}
            _ => shared += 1,
        }
    }
    let mut parts = Vec::new();
    for (count, what) in [
        (open, "open (in one face only)"),
        (shared, "in more than two faces (not manifold)"),
        (flipped, "in two faces that turn the same way (inconsistent orientation)"),
    ] {
        if count > 0 {
            parts.push(format!("{count} edge(s) {what}"));
        }
    }
    if degenerate > 0 {
        parts.push(format!("{degenerate} degenerate face(s)"));
    }
    (!parts.is_empty()).then(|| parts.join(", "))
}

/// The object of an own mesh (named `name`): the base part's vertices then the moving
/// part's (part labels 0 and 1), the hinge as prep's revolute articulation; with what is
/// open about its surface (empty: closed).
pub fn load(name: &str, own: &OwnMesh) -> Result<(Object, Vec<String>), DataError> {
    let mut vertices = Vec::new();
    let mut faces = Vec::new();
    let mut labels = Vec::new();
    let mut problems = Vec::new();
    for (p, file) in own.files.iter().enumerate() {
        let (mesh, open) = read_part(file)?;
        let offset = vertices.len() as u32;
        faces.extend(mesh.faces.iter().map(|f| f.map(|i| i + offset)));
        labels.extend(std::iter::repeat_n(p as u8, mesh.vertices.len()));
        vertices.extend(mesh.vertices);
        problems.extend(open);
    }
    if vertices.len() > MAX_VERTICES {
        return Err(bad(
            &own.files[0],
            format!(
                "its parts have {} vertices together; at most {MAX_VERTICES} fit the tables' vertex ids",
                vertices.len()
            ),
        ));
    }
    let articulation = match (&own.hinge, own.files.len()) {
        (None, 1) => Articulation::Rigid,
        (Some(h), 2) => {
            let norm = h.axis.iter().map(|a| a * a).sum::<f64>().sqrt();
            if !(norm.is_finite() && norm > 1e-9) || h.pivot.iter().any(|c| !c.is_finite()) {
                return Err(bad(
                    &own.files[1],
                    format!(
                        "the hinge's axis {:?} and pivot {:?}: the axis must be a finite nonzero direction, the pivot finite",
                        h.axis, h.pivot
                    ),
                ));
            }
            Articulation::Revolute { axis: h.axis.map(|a| a / norm), pivot: h.pivot }
        }
        (hinge, files) => {
            return Err(bad(
                own.files.first().map_or(Path::new("mesh"), |f| f.as_path()),
                format!(
                    "{files} mesh file(s) with {} hinge: one file alone, or two with a hinge",
                    if hinge.is_some() { "a" } else { "no" }
                ),
            ));
        }
    };
    let (axis, pivot) = match articulation {
        Articulation::Revolute { axis, pivot } => (Some(axis), Some(pivot)),
        Articulation::Rigid => (None, None),
    };
    let mut model = ObjectModel::new(name, vertices, faces, labels, axis);
    model.pivot = pivot;
    Ok((Object { model, articulation }, problems))
}

/// The folder of a generated folder that holds the own meshes' copies.
pub const MESHES: &str = "meshes";

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Copies an own mesh's files into `out/meshes/<sha256>.<ext>` (atomically; a copy already
/// there is kept) and returns what the generated folder records of it.
pub fn record(out: &Path, own: &OwnMesh, problems: &[String]) -> Result<MeshRecord, DataError> {
    let dir = out.join(MESHES);
    std::fs::create_dir_all(&dir).map_err(|source| DataError::Io { path: dir.clone(), source })?;
    let (mut files, mut sha256) = (Vec::new(), Vec::new());
    for file in &own.files {
        let bytes = std::fs::read(file).map_err(|source| DataError::Io { path: file.clone(), source })?;
        let hash = sha256_hex(&bytes);
        let ext = file.extension().and_then(|e| e.to_str()).unwrap_or("obj").to_ascii_lowercase();
        let name = format!("{hash}.{ext}");
        let target = dir.join(&name);
        if !target.is_file() {
            pipeline::store::write_atomic(&target, &bytes).map_err(|e| bad(&target, e.to_string()))?;
        }
        files.push(format!("{MESHES}/{name}"));
        sha256.push(hash);
    }
    Ok(MeshRecord {
        files,
        sha256,
        sources: own.files.iter().map(|f| std::path::absolute(f).unwrap_or_else(|_| f.clone())).collect(),
        hinge: own.hinge.clone(),
        closed: problems.is_empty(),
        problems: problems.to_vec(),
    })
}
