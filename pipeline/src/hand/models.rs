//! [`HandModels`]: both hands of a model folder, loaded side by side, and the hash of
//! everything in them that shapes a posed hand.

use super::{LoadOptions, ManoModel, Side};
use crate::formats::{Error, Result};
use std::path::{Path, PathBuf};

/// [`HandModels::fingerprint`] of the stand-in hand `data/standin_hand.py` writes to
/// `data/hand_model` (a test checks it against the files).
pub const STAND_IN_FINGERPRINT: &str = "832a239f27ece4cfa539634ec952253afa6e3249da847f7687ef135544649087";

/// Both hands of a model folder.
#[derive(Clone, Debug)]
pub struct HandModels {
    pub left: ManoModel,
    pub right: ManoModel,
}

impl HandModels {
    /// Loads `MANO_LEFT` and `MANO_RIGHT` (`.pkl` or `.npz`) from a folder.
    pub fn load_dir(dir: &Path, options: &LoadOptions) -> Result<HandModels> {
        let find =
            |stem: &str| -> Result<PathBuf> {
                ["pkl", "npz"].iter().map(|ext| dir.join(format!("{stem}.{ext}"))).find(|p| p.is_file()).ok_or_else(
                    || Error::malformed("mano", format!("no {stem}.pkl or {stem}.npz in {}", dir.display())),
                )
            };
        let (left_path, right_path) = (find("MANO_LEFT")?, find("MANO_RIGHT")?);
        // the two files parse side by side (tens of milliseconds each, before any work can start)
        let (left, right) = std::thread::scope(|scope| {
            let left =
                scope.spawn(|| ManoModel::load(&left_path, &LoadOptions { side: Some(Side::Left), ..options.clone() }));
            let right = ManoModel::load(&right_path, &LoadOptions { side: Some(Side::Right), ..options.clone() });
            (left.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)), right)
        });
        Ok(HandModels { left: left?, right: right? })
    }

    /// SHA-256 of the right hand's rest template (`v_template`, f64 little-endian): what
    /// tells the stand-in hand of `data/hand_model` ([`STAND_IN_FINGERPRINT`]) from MANO,
    /// whatever file it was loaded from and whichever fix was applied.
    pub fn fingerprint(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut hasher = Sha256::new();
        for v in self.right.v_template.iter().flatten() {
            hasher.update(v.to_le_bytes());
        }
        hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Whether this is the stand-in hand of `data/hand_model` (not MANO): real captures
    /// posed with it lose their contact (prep refuses them, `datasets::made_with_stand_in`).
    pub fn is_stand_in(&self) -> bool {
        self.fingerprint() == STAND_IN_FINGERPRINT
    }

    /// SHA-256 of everything in both models that shapes a posed hand (templates, faces,
    /// blend shapes, regressor, weights, tree, PCA basis and mean), so that an output made
    /// with another MANO, or with the left-hand shapedirs fix, never passes for this one.
    pub fn content_hash(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut hasher = Sha256::new();
        let mut floats = |values: &mut dyn Iterator<Item = f64>| {
            for v in values {
                hasher.update(v.to_le_bytes());
            }
        };
        for model in [&self.left, &self.right] {
            floats(&mut model.v_template.iter().flatten().copied());
            floats(&mut model.shapedirs.iter().copied());
            floats(&mut model.posedirs.iter().copied());
            floats(&mut model.weights.iter().flatten().copied());
            floats(&mut model.hands_components.iter().copied());
            floats(&mut model.hands_mean.iter().copied());
            for row in &model.j_regressor {
                floats(&mut row.iter().flat_map(|&(i, w)| [i as f64, w]));
                floats(&mut std::iter::once(f64::NAN)); // row separator
            }
            floats(&mut model.faces.iter().flatten().map(|&i| f64::from(i)));
            floats(&mut model.parents.iter().map(|p| p.map_or(-1.0, |p| p as f64)));
            floats(&mut [model.num_betas as f64, model.side.index() as f64].into_iter());
        }
        hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}
