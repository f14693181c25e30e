//! `train`: the two ManiDext diffusion stages (contact and correspondence maps on the
//! object, then bimanual hand poses with residual guidance), trained from prep shards on
//! burn 0.22.1 (TRAINING.md), sampled, scored with the paper's metrics and shown.
//!
//! The folders, each depending only on those above it:
//!
//! ```text
//! data/     reading a prep output: the checked dataset, one sequence's columns, the loader, objects
//! learn/    the learning core: diffusion, the denoiser, stage 1, stage 2, MANO on tensors, --device
//! run/      the training loop: config, the stage interface, checkpoints, metrics, the loop
//! sample/   inference: both stages from an object trajectory, trajectory files, the generated folder
//! eval/     the paper's metrics: Pen on solids, V-Contact, V-MPVPE, AUC, CAMS' physical scores
//! view/     looking at it: a sequence as MCAP for Foxglove, one frame as a PNG
//! export    the generated hands for other tools: MANO parameters (npz), meshes (ply, glb)
//! ```
//!
//! [`eval`] uses [`sample`], [`run`], [`learn`] and [`data`]; [`view`] uses [`sample`],
//! [`run`] and [`data`]; [`sample`] uses [`run`] (to open a trained run), [`learn`] and
//! [`data`]; [`export`] uses [`view`], [`sample`], [`run`] and [`data`]; nothing imports
//! upwards.

pub mod data;
pub mod eval;
pub mod export;
pub mod learn;
pub mod run;
pub mod sample;
pub mod view;
