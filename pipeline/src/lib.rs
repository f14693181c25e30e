//! `pipeline`: everything between raw dataset files and analysis-ready tables.
//!
//! - [`formats`] reads the containers the datasets really ship (`.npy`/`.npz`, pickles
//!   interpreted by an allow-list without executing anything, `torch.save` zips, `.obj`
//!   and `.ply` meshes) into a value tree with typed, path-reporting accessors.
//! - [`hand`] loads the MANO hand model from its original py2 pickle layout (or a
//!   chumpy-free conversion, or `.npz`) and runs linear blend skinning exactly as smplx
//!   does, batched over frames with rayon.
//!
//! Nothing here depends on a deep-learning framework: training lives in `train`.

pub mod datasets;
pub mod embed;
pub mod formats;
pub mod geometry;
pub mod hand;
mod hex;
pub mod posing;
pub mod prep;
#[cfg(feature = "sql")]
pub mod query;
pub mod stages;
pub mod store;
