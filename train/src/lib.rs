//! `train`: the two ManiDext diffusion stages (contact and correspondence maps on the
//! object, then bimanual hand poses with residual guidance), trained from prep shards on
//! burn 0.22.1 (TRAINING.md).
//!
//! Built so far: [`data`] (the shard loader: epoch plan, windows, worker threads with a
//! reorder buffer, a byte-budgeted cache) and [`diffusion`] (MDM's schedule, forward
//! process, posterior, respacing and ancestral sampling loop), shared by both stages and
//! by sampling. The denoiser, the stages and the loop are the next steps.

pub mod data;
pub mod diffusion;
pub mod model;
pub mod run;
pub mod stage1;
