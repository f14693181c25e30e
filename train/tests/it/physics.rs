//! The physical consistency scores (CAMS' metrics) and their NNLS on hand-made cases.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use pipeline::datasets::Articulation;
use pipeline::posing::Rigid;
use pipeline::stages::object::ObjectModel;
use train::data::objects::Object;
use train::eval::physics::{articulation, contact_movement, nnls};

#[test]
fn nnls_solves_hand_made_problems_and_meets_its_optimality_conditions() {
    let eye = DMatrix::<f64>::identity(3, 3);
    let (x, r) = nnls(&eye, &DVector::from_vec(vec![1.0, 2.0, 3.0]));
    assert!((x - DVector::from_vec(vec![1.0, 2.0, 3.0])).norm() < 1e-12 && r < 1e-12);
    let (x, r) = nnls(&eye, &DVector::from_vec(vec![1.0, -2.0, 3.0]));
    assert!((&x - DVector::from_vec(vec![1.0, 0.0, 3.0])).norm() < 1e-12, "{x}");
    assert!((r - 2.0).abs() < 1e-12);
    // two rays spanning a cone in the plane: b inside is exact, b outside projects
    let a = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, -1.0]);
    let (x, r) = nnls(&a, &DVector::from_vec(vec![2.0, 0.0]));
    assert!((x - DVector::from_vec(vec![1.0, 1.0])).norm() < 1e-12 && r < 1e-12);
    let (_, r) = nnls(&a, &DVector::from_vec(vec![-1.0, 0.0]));
    assert!((r - 1.0).abs() < 1e-12, "the cone lies in x ≥ |y|: the nearest point is 0");
    // random problems: the KKT conditions
    let mut rng = pipeline::geometry::rng::SplitMix64::new(7);
    let mut u = move || rng.next_53() / (1u64 << 53) as f64 * 2.0 - 1.0;
    for _ in 0..50 {
        let a = DMatrix::from_fn(12, 40, |_, _| u());
        let b = DVector::from_fn(12, |_, _| u() * 5.0);
        let (x, r) = nnls(&a, &b);
        let w = a.transpose() * (&b - &a * &x);
        assert!(x.iter().all(|&v| v >= 0.0));
        assert!(w.iter().all(|&v| v <= 1e-8), "no column improves: {w}");
        for j in 0..40 {
            if x[j] > 0.0 {
                assert!(w[j].abs() <= 1e-8, "a used column is stationary");
            }
        }
        assert!((r - (&a * &x - &b).norm()).abs() < 1e-12);
    }
}

/// The 12 outward triangles of a box whose vertex i is corner (i & 1, i >> 1 & 1, i >> 2 & 1),
/// the bottom face's two first.
const BOX_FACES: [[u32; 3]; 12] = [
    [0, 2, 1],
    [1, 2, 3],
    [4, 5, 6],
    [5, 7, 6],
    [0, 1, 4],
    [1, 5, 4],
    [2, 6, 3],
    [3, 6, 7],
    [0, 4, 2],
    [2, 4, 6],
    [1, 3, 5],
    [3, 7, 5],
];

/// A 4 cm cube on [0, 0.04]³ with a 5 × 5 vertex grid on its bottom face.
fn cube() -> Object {
    let mut v: Vec<[f64; 3]> =
        (0..8).map(|i| [0.04 * (i & 1) as f64, 0.04 * ((i >> 1) & 1) as f64, 0.04 * ((i >> 2) & 1) as f64]).collect();
    let f: Vec<[u32; 3]> = BOX_FACES.to_vec();
    // interior bottom vertices lie on the bottom face (normal 0 from no face: use the faces'
    // own bottom triangles by splitting them is not needed for the support test)
    let mut bottom_faces = Vec::new();
    let base = v.len() as u32;
    for i in 0..5 {
        for j in 0..5 {
            v.push([0.01 * i as f64, 0.01 * j as f64, 0.0]);
        }
    }
    // a bottom face made of the grid, replacing the two corner triangles
    let id = |i: u32, j: u32| base + i * 5 + j;
    for i in 0..4 {
        for j in 0..4 {
            bottom_faces.push([id(i, j), id(i, j + 1), id(i + 1, j)]);
            bottom_faces.push([id(i + 1, j), id(i, j + 1), id(i + 1, j + 1)]);
        }
    }
    let faces: Vec<[u32; 3]> = f.into_iter().skip(2).chain(bottom_faces).collect();
    let labels = vec![0u8; v.len()];
    Object { model: ObjectModel::new("cube", v, faces, labels, None), articulation: Articulation::Rigid }
}

fn at(z: f64) -> Rigid {
    Rigid { rotation: Matrix3::identity(), translation: Vector3::new(0.0, 0.0, z) }
}

#[test]
fn an_object_at_rest_on_the_table_or_held_from_below_is_consistent_and_one_in_the_air_is_not() {
    let object = cube();
    let t = 6;
    let angles = vec![0.0; t];
    let none: Vec<Vec<[f64; 3]>> = vec![Vec::new(); t];
    // resting on the table: the table carries it
    let resting: Vec<Rigid> = (0..t).map(|_| at(0.0)).collect();
    assert_eq!(contact_movement(&object, &resting, &angles, &none, 0), Some(1.0));
    // lifted 10 cm after the first frame, nothing holds it
    let lifted: Vec<Rigid> = (0..t).map(|k| at(if k == 0 { 0.0 } else { 0.1 })).collect();
    assert_eq!(contact_movement(&object, &lifted, &angles, &none, 0), Some(0.0));
    // a hand's vertices 1 mm under its bottom face (object frame) hold it up
    let palm: Vec<[f64; 3]> =
        (0..5).flat_map(|i| (0..5).map(move |j| [0.01 * i as f64, 0.01 * j as f64, -0.001])).collect();
    let held: Vec<Vec<[f64; 3]>> = vec![palm.clone(); t];
    assert_eq!(contact_movement(&object, &lifted, &angles, &held, 0), Some(1.0));
    // a hand 5 cm away does not
    let away: Vec<Vec<[f64; 3]>> = vec![palm.iter().map(|p| [p[0], p[1], p[2] - 0.05]).collect(); t];
    assert_eq!(contact_movement(&object, &lifted, &angles, &away, 0), Some(0.0));
    // a hand on top can only push down: it cannot hold the object in the air
    let top: Vec<Vec<[f64; 3]>> = vec![
        (0..5)
            .flat_map(|i| (0..5).map(move |j| [0.005 + 0.0075 * i as f64, 0.005 + 0.0075 * j as f64, 0.041]))
            .collect();
        t
    ];
    assert_eq!(contact_movement(&object, &lifted, &angles, &top, 0), Some(0.0));
    // too short
    assert_eq!(contact_movement(&object, &resting[..2], &angles[..2], &none[..2], 0), None);
}

#[test]
fn articulation_consistency_is_one_for_a_rigid_object_and_undefined_without_relative_motion() {
    let object = cube();
    let t = 4;
    let world: Vec<Rigid> = (0..t).map(|_| at(0.0)).collect();
    assert_eq!(articulation(&object, &world, &vec![0.0; t], &vec![Vec::new(); t], 0), Some(1.0));
    // two parts on a hinge that never moves
    let mut model = cube().model;
    let labels: Vec<u8> = model.vertices.iter().map(|v| u8::from(v[2] > 0.02)).collect();
    model = ObjectModel::new("hinged", model.vertices.clone(), model.faces.clone(), labels, Some([1.0, 0.0, 0.0]));
    let hinged =
        Object { model, articulation: Articulation::Revolute { axis: [1.0, 0.0, 0.0], pivot: [0.0, 0.0, 0.02] } };
    assert_eq!(articulation(&hinged, &world, &vec![0.3; t], &vec![Vec::new(); t], 0), None);
    // when it moves, the score is a share of the moving frames
    let opening: Vec<f64> = (0..t).map(|k| 0.1 * k as f64).collect();
    let s = articulation(&hinged, &world, &opening, &vec![Vec::new(); t], 0).unwrap();
    assert!((0.0..=1.0).contains(&s));
}

/// A closed box `[lo, lo + size]` (8 vertices, 12 outward triangles) appended to a mesh.
fn push_box(v: &mut Vec<[f64; 3]>, f: &mut Vec<[u32; 3]>, lo: [f64; 3], size: [f64; 3]) {
    let base = v.len() as u32;
    for i in 0..8usize {
        v.push(std::array::from_fn(|k| lo[k] + size[k] * ((i >> k) & 1) as f64));
    }
    for t in BOX_FACES {
        f.push(t.map(|i| base + i));
    }
}

#[test]
fn articulation_consistency_of_two_flaps_on_a_hinge_is_the_share_of_frames_whose_torques_pass() {
    // two 4 cm boxes either side of a hinge along x through the origin: part 0 (the base)
    // at y ∈ [−6, −2] cm, part 1 at y ∈ [2, 6] cm, both z ∈ [0, 4] cm; lifted off the
    // table after frame 0, so no table force acts on frames 1 … T−1
    let (mut v, mut f) = (Vec::new(), Vec::new());
    push_box(&mut v, &mut f, [0.0, -0.06, 0.0], [0.04; 3]);
    push_box(&mut v, &mut f, [0.0, 0.02, 0.0], [0.04; 3]);
    let labels: Vec<u8> = (0..16).map(|i| u8::from(i >= 8)).collect();
    let model = ObjectModel::new("flaps", v.clone(), f, labels, Some([1.0, 0.0, 0.0]));
    let flaps = Object { model, articulation: Articulation::Revolute { axis: [1.0, 0.0, 0.0], pivot: [0.0; 3] } };
    let t = 6;
    let world: Vec<Rigid> = (0..t).map(|k| at(if k == 0 { 0.0 } else { 0.1 })).collect();
    // frame 0 → 1 does not move the hinge: frames 1, 2, 3 and 4 are the moving ones
    let opening: Vec<f64> = [0.0, 0.0, 0.01, 0.02, 0.03, 0.04].to_vec();
    let closing: Vec<f64> = opening.iter().map(|a| -a).collect();
    let none: Vec<Vec<[f64; 3]>> = vec![Vec::new(); t];
    // By hand, with the axis oriented as the motion (+x opening, −x closing) and d̄ the
    // mean distance of a part's vertices to the axis, (2 + 6 + √52 + √20)/4 cm = 4.92 cm:
    // gravity at the COMs (y = ∓4 cm, z = 2 cm) has torques ∓4 cm·N about +x. Opening, part
    // 0's largest torque is then 0 and no frame passes; closing, both parts' torques are
    // 4/4.92 = 0.81 > 0.3 the right way and every frame passes.
    assert_eq!(articulation(&flaps, &world, &opening, &none, 0), Some(0.0));
    assert_eq!(articulation(&flaps, &world, &closing, &none, 0), Some(1.0));
    // Opening with a hand under each flap's outer bottom edge (at its vertices, y = ∓6 cm,
    // z = 0) in frames 1 and 3: the contact forces −n push up and in, with torques ±6 cm ·
    // n_z about +x, n_z ≥ 1/3 for a box corner's area-weighted normal: at least
    // 6/3/4.92 = 0.41 > 0.3 for both parts. Two of the four moving frames pass.
    let corners: Vec<[f64; 3]> = v.iter().filter(|p| p[1].abs() > 0.059 && p[2] == 0.0).copied().collect();
    assert_eq!(corners.len(), 4);
    let held: Vec<Vec<[f64; 3]>> =
        (0..t).map(|k| if k == 1 || k == 3 { corners.clone() } else { Vec::new() }).collect();
    assert_eq!(articulation(&flaps, &world, &opening, &held, 0), Some(0.5));
    // a hand under one flap only holds nothing open
    let one: Vec<Vec<[f64; 3]>> = held.iter().map(|h| h.iter().filter(|p| p[1] < 0.0).copied().collect()).collect();
    assert_eq!(articulation(&flaps, &world, &opening, &one, 0), Some(0.0));
}
