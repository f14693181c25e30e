//! `train`: the two ManiDext diffusion stages (contact and correspondence maps on the
//! object, then bimanual hand poses with residual guidance), trained from prep shards.
//!
//! Not built yet: this crate holds the place in the workspace so that the dependency
//! direction `src → train → pipeline → schemas` is fixed from the start.
