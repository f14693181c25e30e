//! The learning core: the two stages' batches, conditions and losses and the parts they
//! share, with no loop around them (the loop sees a stage through `run::Stage`). `learn/`
//! may import [`crate::data`], `pipeline` and `schemas`; the training loop (`run/`),
//! inference, metrics and viewing build on it, never the other way round.
//!
//! - [`diffusion`]: MDM's cosine schedule, forward process, posterior, respacing and
//!   ancestral sampling loop, shared by both stages and by sampling.
//! - [`model`]: the denoiser both stages share (MDM's transformer encoder).
//! - [`encoder`]: its post-norm transformer encoder (burn-nn's computation, on rows).
//! - [`stage1`]: the contact and embedding maps on the object (paper §5.2).
//! - [`stage2`]: both hands with residual guidance (paper §5.3), and the Tab. 2 baselines
//!   as switches of its condition.
//! - [`normalise`]: the train split's statistics and the standardisation they give.
//! - [`mano`]: MANO on tensors, for stage 2's losses and residual.
//! - [`noise`]: the training steps' diffusion noise and dropout masks, pure functions of
//!   their keys.
//! - [`reduce`]: whole-tensor sums with the same bits at any thread count.
//! - [`device`]: `--device flex|vulkan|cuda`.

pub mod device;
pub mod diffusion;
pub mod encoder;
pub mod mano;
pub mod model;
pub mod noise;
pub mod normalise;
pub mod reduce;
pub mod stage1;
pub mod stage2;
