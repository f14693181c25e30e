//! Loading a [`ManoModel`]: the original py2 pickle, chumpy-free conversions and `.npz`
//! files with the same keys, checked as they are read.

use super::{LoadOptions, ManoModel, NUM_JOINTS, POSE_BASIS, POSE_DIM, Side};
use crate::formats::{self, At, Error, Result, Value};
use std::path::Path;

fn bad_model(at: &At<'_>, what: impl Into<String>, found: impl Into<String>) -> Error {
    Error::Unexpected { path: at.path().to_owned(), expected: what.into(), found: found.into() }
}

impl ManoModel {
    /// Loads `MANO_{LEFT,RIGHT}.pkl` (original or chumpy-free) or an `.npz` with the same keys.
    pub fn load(path: &Path, options: &LoadOptions) -> Result<ManoModel> {
        let side = Side::from_file_name(path).or(options.side).ok_or_else(|| {
            Error::malformed(
                "mano",
                "cannot tell the hand side from the file name; name it MANO_LEFT/MANO_RIGHT or give the side",
            )
            .in_file(path)
        })?;
        let value = formats::load(path)?;
        let mut model = ManoModel::from_value(&value, side, options).map_err(|e| e.in_file(path))?;
        model.source = Some(path.to_owned());
        Ok(model)
    }

    /// Builds the model from a loaded value tree (any of the three layouts).
    pub fn from_value(value: &Value, side: Side, options: &LoadOptions) -> Result<ManoModel> {
        let root = value.at();
        let v_template = root.get("v_template")?.f64_array("V,3")?;
        let v = v_template.shape[0];
        let faces = root.get("f")?.i64_array("F,3")?;
        let shapedirs = root.get("shapedirs")?.f64_array(&format!("{v},3,B"))?;
        let posedirs = root.get("posedirs")?.f64_array(&format!("{v},3,{POSE_BASIS}"))?;
        let weights = root.get("weights")?.f64_array(&format!("{v},{NUM_JOINTS}"))?;
        let hands_components = root.get("hands_components")?.f64_array(&format!("{POSE_DIM},{POSE_DIM}"))?;
        let hands_mean = root.get("hands_mean")?.f64_array(&format!("{POSE_DIM}"))?;

        let j_at = root.get("J_regressor")?;
        let j_regressor: Vec<Vec<(usize, f64)>> = match j_at.as_csc() {
            Ok(csc) => {
                if (csc.rows, csc.cols) != (NUM_JOINTS, v) {
                    return Err(bad_model(
                        &j_at,
                        format!("sparse ({NUM_JOINTS}, {v})"),
                        format!("({}, {})", csc.rows, csc.cols),
                    ));
                }
                let mut rows = vec![Vec::new(); NUM_JOINTS];
                for col in 0..csc.cols {
                    for p in csc.indptr[col]..csc.indptr[col + 1] {
                        rows[csc.indices[p]].push((col, csc.data[p]));
                    }
                }
                rows
            }
            Err(_) => {
                let dense = j_at.f64_array(&format!("{NUM_JOINTS},{v}"))?;
                (0..NUM_JOINTS)
                    .map(|j| {
                        dense.row(j).iter().enumerate().filter(|(_, w)| **w != 0.0).map(|(i, w)| (i, *w)).collect()
                    })
                    .collect()
            }
        };

        let kt_at = root.get("kintree_table")?;
        let kintree = kt_at.i64_array(&format!("2,{NUM_JOINTS}"))?;
        let mut parents = [None; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let (parent, id) = (kintree.data[j], kintree.data[NUM_JOINTS + j]);
            if id != j as i64 {
                return Err(bad_model(
                    &kt_at,
                    format!("joint ids 0..{NUM_JOINTS} in order"),
                    format!("id {id} at column {j}"),
                ));
            }
            parents[j] = match parent {
                4294967295 | -1 if j == 0 => None,
                p if j > 0 && (0..j as i64).contains(&p) => Some(p as usize),
                p => {
                    return Err(bad_model(
                        &kt_at,
                        "a parent before each joint (root: 4294967295)",
                        format!("parent {p} of joint {j}"),
                    ));
                }
            };
        }

        let mut faces_out = Vec::with_capacity(faces.shape[0]);
        for f in faces.data.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (slot, &i) in tri.iter_mut().zip(f) {
                *slot = u32::try_from(i)
                    .ok()
                    .filter(|&i| (i as usize) < v)
                    .ok_or_else(|| bad_model(&root, format!("face indices below {v}"), format!("f holds {i}")))?;
            }
            faces_out.push(tri);
        }

        let num_betas = shapedirs.shape[2];
        let mut shapedirs = shapedirs.data;
        if side == Side::Left && options.fix_left_shapedirs {
            for vertex in 0..v {
                for b in 0..num_betas {
                    shapedirs[vertex * 3 * num_betas + b] *= -1.0;
                }
            }
        }
        let model = ManoModel {
            side,
            v_template: v_template.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            faces: faces_out,
            shapedirs,
            num_betas,
            posedirs: posedirs.data,
            j_regressor,
            weights: weights.data.chunks_exact(NUM_JOINTS).map(|c| c.try_into().expect("16 weights")).collect(),
            parents,
            hands_components: hands_components.data,
            hands_mean: hands_mean.data,
            source: None,
        };
        let all_finite =
            model.shapedirs.iter().chain(&model.posedirs).chain(&model.hands_components).all(|x| x.is_finite())
                && model.v_template.iter().flatten().all(|x| x.is_finite());
        if !all_finite {
            return Err(bad_model(&root, "finite model arrays", "NaN or Inf"));
        }
        Ok(model)
    }
}
