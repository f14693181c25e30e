//! `train`: the two ManiDext diffusion stages (contact and correspondence maps on the
//! object, then bimanual hand poses with residual guidance), trained from prep shards on
//! burn 0.22.1 (TRAINING.md).
//!
//! Shared by both stages and by sampling: [`data`] (the shard loader: epoch plan, windows,
//! worker threads with a reorder buffer, a byte-budgeted cache), [`diffusion`] (MDM's
//! schedule, forward process, posterior, respacing and ancestral sampling loop),
//! [`model`] (the denoiser), [`device`] (`--device`) and [`run`] (the loop, checkpoints,
//! metrics, generic over [`run::Stage`]). The stages: [`stage1`] (contact and embedding
//! maps) and [`stage2`] (both hands, with [`mano`]: MANO on tensors).
//!
//! Inference and metrics: [`sample`] (both stages from an object trajectory, stitched
//! windows; [`trajectory`] reads trajectory files) writes a [`generated`] folder; [`eval`]
//! scores it (Pen on [`solid`]s, V-Contact, V-MPVPE, the penetration rate, stage 1's
//! contact AUC, and CAMS' physical scores in [`physics`]) against the data, whose objects
//! [`objects`] reads.
//!
//! Looking at it: [`view`] writes one sequence (and a generated sample) as an MCAP file for
//! Foxglove; [`render`] draws one frame of it as a PNG.

pub mod data;
pub mod device;
pub mod diffusion;
pub mod eval;
pub mod generated;
pub mod mano;
pub mod model;
pub mod objects;
pub mod physics;
pub mod render;
pub mod run;
pub mod sample;
pub mod solid;
pub mod stage1;
pub mod stage2;
pub mod trajectory;
pub mod view;
