//! MANO on tensors (TRAINING.md, Stage 2): the hands of stage 2's losses and residual,
//! posed by the same formulas as `pipeline::hand` (smplx's `lbs.py`), batched and
//! differentiable end to end.
//!
//! A hand is the project's 99-vector `[transl 3 | root 6D 6 | 15 × 6D 90]` (METHOD.md,
//! Conventions: 6D = the first two columns of R; poses are absolute, flat-mean). Posing:
//! 1. shape: `v_shaped = template + shapedirs · β`, rest joints `J = J_regressor · v_shaped`
//!    ([`Mano::shape`]; the template is the model's `v_template` or a hand's personalised
//!    template, such as GRAB's `vtemp`);
//! 2. 6D → R by Gram–Schmidt with `x / √(Σx² + ε²)`, so that the gradient at a zero
//!    vector is finite;
//! 3. pose correctives `(R_j − I)`, j = 1…15, flattened row-major, times `posedirs`;
//! 4. the kinematic chain walked by tree depth (MANO: 3 levels of 5 fingers, each one
//!    batched matrix product);
//! 5. linear blend skinning, `+ transl`; joints = the 16 tree joints + 5 fingertip vertices.
//!
//! Vertex normals come from a fixed vertex–face incidence matrix times the face normals (a
//! matrix product, not a scatter-add, whose order is nondeterministic on GPUs).

use burn::tensor::{Device, Int, Tensor, TensorData};
use pipeline::hand::{ManoModel, NUM_JOINTS, POSE_BASIS, Side};

/// gemm (0.19) takes its small-matrix path, with its own K blocks, when both sides of a
/// product are at most 64 wide: products that must not depend on the batch stay wider.
const GEMM_GENERAL_COLUMNS: usize = 65;

/// Values per hand of the pose vector.
pub const HAND: usize = 99;
/// Joints of the output: 16 tree joints and 5 fingertips.
pub const JOINTS: usize = NUM_JOINTS + 5;
/// ε of the 6D decode's normalisation.
pub const SIXD_EPS: f64 = 1e-6;

/// A batch of shaped hands: vertices `[N, V, 3]` and rest joints `[N, 16, 3]`.
#[derive(Clone, Debug)]
pub struct Shaped {
    pub vertices: Tensor<3>,
    pub joints: Tensor<3>,
}

/// A batch of posed hands: vertices `[N, V, 3]`, joints `[N, 21, 3]`.
#[derive(Clone, Debug)]
pub struct Posed {
    pub vertices: Tensor<3>,
    pub joints: Tensor<3>,
}

/// The joints of one tree depth and where their parents sit in the previous depth.
#[derive(Clone, Debug)]
struct Level {
    joints: Tensor<1, Int>,
    parents: Tensor<1, Int>,
    /// Index of each parent within the previous level's joints.
    parents_in_previous: Tensor<1, Int>,
}

/// One hand side's MANO as device constants.
#[derive(Clone, Debug)]
pub struct Mano {
    pub side: Side,
    vertices: usize,
    betas: usize,
    /// `[V, 3]`
    v_template: Tensor<2>,
    /// `[B, V·3]`
    shapedirs: Tensor<2>,
    /// `[135, V·3]`
    posedirs: Tensor<2>,
    /// `[16, V]`
    j_regressor: Tensor<2>,
    /// `[V, 16]`
    weights: Tensor<2>,
    levels: Vec<Level>,
    /// From the levels' order back to joint order.
    joint_order: Tensor<1, Int>,
    root: Tensor<1, Int>,
    /// Each face's three corners, `[F]` each.
    corners: [Tensor<1, Int>; 3],
    /// `[V, F]`: 1 where the vertex is a corner of the face.
    incidence: Tensor<2>,
    tips: Tensor<1, Int>,
    faces: Vec<[u32; 3]>,
}

fn ints(values: &[usize], device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = values.iter().map(|&x| x as i64).collect();
    Tensor::from_data(TensorData::new(v, [values.len()]), device)
}

fn floats<const D: usize>(values: Vec<f64>, shape: [usize; D], device: &Device) -> Tensor<D> {
    let v: Vec<f32> = values.into_iter().map(|x| x as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Normalises along the last dimension of size 3 as `x / √(Σx² + ε²)`.
fn normalise<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = (x.clone().powi_scalar(2).sum_dim(D - 1) + SIXD_EPS * SIXD_EPS).sqrt();
    x / norm
}

/// Cross product along the last dimension (size 3), from slices (differentiable).
pub fn cross<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    let c = |t: &Tensor<D>, i| t.clone().narrow(D - 1, i, 1);
    let (a0, a1, a2) = (c(&a, 0), c(&a, 1), c(&a, 2));
    let (b0, b1, b2) = (c(&b, 0), c(&b, 1), c(&b, 2));
    Tensor::cat(
        vec![a1.clone() * b2.clone() - a2.clone() * b1.clone(), a2 * b0.clone() - a0.clone() * b2, a0 * b1 - a1 * b0],
        D - 1,
    )
}

/// 6D → rotation matrices: `[..., 6]` → `[..., 3, 3]` (columns b1, b2, b3), Gram–Schmidt.
pub fn rotations_from_6d(x: Tensor<3>) -> Tensor<4> {
    let c0 = x.clone().narrow(2, 0, 3);
    let c1 = x.narrow(2, 3, 3);
    let b1 = normalise(c0);
    let b2 = normalise(c1.clone() - b1.clone() * (b1.clone() * c1).sum_dim(2));
    let b3 = cross(b1.clone(), b2.clone());
    Tensor::stack(vec![b1, b2, b3], 3)
}

impl Mano {
    /// The constants of `model` on `device`.
    pub fn new(model: &ManoModel, fingertips: [usize; 5], device: &Device) -> Result<Mano, String> {
        let v = model.num_vertices();
        let b = model.num_betas;
        if let Some(&tip) = fingertips.iter().find(|&&t| t >= v) {
            return Err(format!("fingertip vertex {tip} outside the {v}-vertex hand model"));
        }
        if model.posedirs.len() != v * 3 * POSE_BASIS || model.shapedirs.len() != v * 3 * b {
            return Err(format!("hand model arrays do not match its {v} vertices"));
        }
        // shapedirs V×3×B → [B, V·3]; posedirs V×3×135 → [135, V·3]
        let mut shapedirs = vec![0.0; b * v * 3];
        for (row, dirs) in model.shapedirs.chunks_exact(b.max(1)).enumerate().take(v * 3) {
            for (k, &d) in dirs.iter().enumerate() {
                shapedirs[k * v * 3 + row] = d;
            }
        }
        let mut posedirs = vec![0.0; POSE_BASIS * v * 3];
        for (row, dirs) in model.posedirs.chunks_exact(POSE_BASIS).enumerate() {
            for (k, &d) in dirs.iter().enumerate() {
                posedirs[k * v * 3 + row] = d;
            }
        }
        let mut j_regressor = vec![0.0; NUM_JOINTS * v];
        for (j, row) in model.j_regressor.iter().enumerate() {
            for &(vertex, w) in row {
                j_regressor[j * v + vertex] += w;
            }
        }
        let weights: Vec<f64> = model.weights.iter().flatten().copied().collect();
        // tree depths
        let mut depth = [0usize; NUM_JOINTS];
        for (j, slot) in depth.iter_mut().enumerate() {
            let mut at = j;
            while let Some(p) = model.parents[at] {
                *slot += 1;
                at = p;
                if *slot > NUM_JOINTS {
                    return Err("the hand model's kinematic tree has a cycle".into());
                }
            }
        }
        let roots: Vec<usize> = (0..NUM_JOINTS).filter(|&j| depth[j] == 0).collect();
        if roots != [0] {
            return Err(format!("the hand model's tree has roots {roots:?}, expected joint 0 alone"));
        }
        let deepest = depth.iter().copied().max().unwrap_or(0);
        let mut order = vec![0usize];
        let mut previous = vec![0usize];
        let mut levels = Vec::new();
        for d in 1..=deepest {
            let joints: Vec<usize> = (0..NUM_JOINTS).filter(|&j| depth[j] == d).collect();
            let parents: Vec<usize> = joints.iter().map(|&j| model.parents[j].expect("not the root")).collect();
            let in_previous: Vec<usize> =
                parents.iter().map(|p| previous.iter().position(|q| q == p).expect("parent one level up")).collect();
            levels.push(Level {
                joints: ints(&joints, device),
                parents: ints(&parents, device),
                parents_in_previous: ints(&in_previous, device),
            });
            order.extend(&joints);
            previous = joints;
        }
        let mut joint_order = vec![0usize; NUM_JOINTS];
        for (position, &j) in order.iter().enumerate() {
            joint_order[j] = position;
        }
        let f = model.faces.len();
        let mut incidence = vec![0.0; v * f];
        for (face, corners) in model.faces.iter().enumerate() {
            for &c in corners {
                if c as usize >= v {
                    return Err(format!("face {face} names vertex {c} of a {v}-vertex model"));
                }
                incidence[c as usize * f + face] = 1.0;
            }
        }
        let corner = |k: usize| ints(&model.faces.iter().map(|c| c[k] as usize).collect::<Vec<_>>(), device);
        Ok(Mano {
            side: model.side,
            vertices: v,
            betas: b,
            v_template: floats(model.v_template.iter().flatten().copied().collect(), [v, 3], device),
            shapedirs: floats(shapedirs, [b, v * 3], device),
            posedirs: floats(posedirs, [POSE_BASIS, v * 3], device),
            j_regressor: floats(j_regressor, [NUM_JOINTS, v], device),
            weights: floats(weights, [v, NUM_JOINTS], device),
            levels,
            joint_order: ints(&joint_order, device),
            root: ints(&[0], device),
            corners: [corner(0), corner(1), corner(2)],
            incidence: floats(incidence, [v, f], device),
            tips: ints(&fingertips, device),
            faces: model.faces.clone(),
        })
    }

    pub fn num_vertices(&self) -> usize {
        self.vertices
    }

    pub fn num_betas(&self) -> usize {
        self.betas
    }

    /// The triangles (vertex ids).
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// The model's own template, `[V, 3]`.
    pub fn template(&self) -> Tensor<2> {
        self.v_template.clone()
    }

    /// Shapes `N` hands: `template` `[N, V, 3]` (None: the model's `v_template` for all),
    /// `betas` `[N, B]`.
    pub fn shape(&self, template: Option<Tensor<3>>, betas: Tensor<2>) -> Shaped {
        let [n, b] = betas.dims();
        assert_eq!(b, self.betas, "betas per hand");
        let v = self.vertices;
        let template = template.unwrap_or_else(|| self.v_template.clone().unsqueeze_dim::<3>(0).expand([n, v, 3]));
        let vertices = template + betas.matmul(self.shapedirs.clone()).reshape([n, v, 3]);
        // J = J_regressor · v for every hand: [16, V] · [V, N·3], at least
        // `GEMM_GENERAL_COLUMNS` columns (zeros after the hands'), so that a hand's joints
        // are the same bits however many hands are shaped beside it: gemm sums the V = 778
        // products in other blocks when both sides are at most 64 wide (K split 512 + 266)
        // than otherwise (389 + 389), and sampling must not depend on its batch
        let columns = vertices.clone().swap_dims(0, 1).reshape([v, n * 3]);
        let columns = if n * 3 < GEMM_GENERAL_COLUMNS {
            Tensor::cat(vec![columns, Tensor::zeros([v, GEMM_GENERAL_COLUMNS - n * 3], &vertices.device())], 1)
        } else {
            columns
        };
        let joints =
            self.j_regressor.clone().matmul(columns).narrow(1, 0, n * 3).reshape([NUM_JOINTS, n, 3]).swap_dims(0, 1);
        Shaped { vertices, joints }
    }

    /// Poses `hands` `[N, 99]` on their shapes.
    pub fn forward(&self, hands: Tensor<2>, shaped: &Shaped) -> Posed {
        let [n, width] = hands.dims();
        assert_eq!(width, HAND, "values per hand");
        let v = self.vertices;
        let device = hands.device();
        let transl = hands.clone().narrow(1, 0, 3);
        let rotations = rotations_from_6d(hands.narrow(1, 3, 6 * NUM_JOINTS).reshape([n, NUM_JOINTS, 6]));
        // pose correctives: (R_j − I) of joints 1…15, row-major
        let eye = Tensor::<2>::eye(3, &device).reshape([1, 1, 3, 3]);
        let feature = (rotations.clone().narrow(1, 1, NUM_JOINTS - 1) - eye).reshape([n, POSE_BASIS]);
        let posed = shaped.vertices.clone() + feature.matmul(self.posedirs.clone()).reshape([n, v, 3]);
        // the chain by depth: world rotation and position of every joint
        let rest = shaped.joints.clone();
        let mut world_rot = vec![rotations.clone().select(1, self.root.clone())];
        let mut world_pos = vec![rest.clone().select(1, self.root.clone())];
        for level in &self.levels {
            let parent_rot = world_rot.last().expect("root").clone().select(1, level.parents_in_previous.clone());
            let parent_pos = world_pos.last().expect("root").clone().select(1, level.parents_in_previous.clone());
            let local = rotations.clone().select(1, level.joints.clone());
            let offset = rest.clone().select(1, level.joints.clone()) - rest.clone().select(1, level.parents.clone());
            let count = offset.dims()[1];
            let moved = parent_rot.clone().matmul(offset.reshape([n, count, 3, 1])).reshape([n, count, 3]);
            world_rot.push(parent_rot.matmul(local));
            world_pos.push(moved + parent_pos);
        }
        let world_rot = Tensor::cat(world_rot, 1).select(1, self.joint_order.clone());
        let world_pos = Tensor::cat(world_pos, 1).select(1, self.joint_order.clone());
        // skinning transforms A_j = [G_R | G_t − G_R · J_j], blended per vertex: [V, 16] · [16, N·12]
        let shift = world_pos.clone()
            - world_rot.clone().matmul(rest.reshape([n, NUM_JOINTS, 3, 1])).reshape([n, NUM_JOINTS, 3]);
        let transforms = Tensor::cat(vec![world_rot, shift.reshape([n, NUM_JOINTS, 3, 1])], 3);
        let blended = self
            .weights
            .clone()
            .matmul(transforms.swap_dims(0, 1).reshape([NUM_JOINTS, n * 12]))
            .reshape([v, n, 3, 4])
            .swap_dims(0, 1);
        let homogeneous = Tensor::cat(vec![posed, Tensor::ones([n, v, 1], &device)], 2).reshape([n, v, 1, 4]);
        let transl = transl.reshape([n, 1, 3]);
        let vertices = (blended * homogeneous).sum_dim(3).reshape([n, v, 3]) + transl.clone();
        let tips = vertices.clone().select(1, self.tips.clone());
        let joints = Tensor::cat(vec![world_pos + transl, tips], 1);
        Posed { vertices, joints }
    }

    /// Unit vertex normals `[N, V, 3]` of posed `vertices` (area-weighted face normals summed
    /// by the incidence matrix).
    pub fn normals(&self, vertices: Tensor<3>) -> Tensor<3> {
        let [n, v, _] = vertices.dims();
        let corner = |k: usize| vertices.clone().select(1, self.corners[k].clone());
        let (a, b, c) = (corner(0), corner(1), corner(2));
        let faces = cross(b - a.clone(), c - a);
        let f = faces.dims()[1];
        let summed = self.incidence.clone().matmul(faces.swap_dims(0, 1).reshape([f, n * 3])).reshape([v, n, 3]);
        normalise(summed.swap_dims(0, 1))
    }
}
