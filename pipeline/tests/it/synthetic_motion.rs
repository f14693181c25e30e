//! The learning benchmark's motion set can be learnt: its grasp follows from ψ as prep
//! computes it. `data/synthetic_motion.npz` holds the object poses (GRAB's encoding, 30 fps)
//! and grasps of 60 sequences written by `data/make_synthetic.py --contacts motion
//! --sequences 60 --trajectories data/synthetic_motion.npz` (numpy); this test reads them
//! as prep's GRAB reader does (`posing::grab_object`), computes ψ's object-frame velocity
//! with prep's own `canon::object_motion`, and gives each test sequence the grasp of the
//! nearest train centroid of the (x, z) direction of Σ v, per object. The benchmark runs the
//! same classifier on the prepped shards (`scripts/synthetic/learnability.py`).

use pipeline::posing::grab_object;
use pipeline::stages::canon::{ObjectPose, object_motion};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn golden() -> BTreeMap<String, Vec<f64>> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/synthetic_motion.npz");
    let value = pipeline::formats::load(&path).unwrap();
    let at = value.at();
    let mut out = BTreeMap::new();
    for name in ["global_orient", "transl"] {
        out.insert(name.to_owned(), at.get(name).unwrap().f64_array("T,3").unwrap().data);
    }
    for name in ["offsets", "grasp", "object", "test"] {
        let ints = at.get(name).unwrap().i64_array("N").unwrap().data;
        out.insert(name.to_owned(), ints.into_iter().map(|x| x as f64).collect());
    }
    out
}

/// Per sequence: (object, grasp, test, the unit (x, z) direction of Σ v).
fn sequences() -> Vec<(usize, usize, bool, [f64; 2])> {
    let g = golden();
    let (orient, transl, offsets) = (&g["global_orient"], &g["transl"], &g["offsets"]);
    (0..g["grasp"].len())
        .map(|s| {
            let poses: Vec<ObjectPose> = (offsets[s] as usize..offsets[s + 1] as usize)
                .map(|f| {
                    let o = [orient[3 * f], orient[3 * f + 1], orient[3 * f + 2]];
                    let t = [transl[3 * f], transl[3 * f + 1], transl[3 * f + 2]];
                    let rigid = grab_object(o, t);
                    ObjectPose { rotation: rigid.rotation, translation: rigid.translation, articulation: 0.0 }
                })
                .collect();
            let sum = object_motion(&poses).iter().fold([0.0; 3], |a, m| {
                [a[0] + m.linear_velocity[0], a[1] + m.linear_velocity[1], a[2] + m.linear_velocity[2]]
            });
            let norm = sum[0].hypot(sum[2]).max(1e-12);
            (g["object"][s] as usize, g["grasp"][s] as usize, g["test"][s] != 0.0, [sum[0] / norm, sum[2] / norm])
        })
        .collect()
}

#[test]
fn the_motion_sets_grasp_is_recovered_from_psi_by_a_nearest_centroid() {
    let all = sequences();
    assert_eq!(all.len(), 60);
    let grasps: std::collections::BTreeSet<(usize, usize)> = all.iter().map(|s| (s.0, s.1)).collect();
    assert!(grasps.len() >= 10, "the set should use (nearly) all 3 × 4 grasps, has {}", grasps.len());
    let mut centroids: BTreeMap<(usize, usize), ([f64; 2], usize)> = BTreeMap::new();
    for &(object, grasp, test, d) in &all {
        if !test {
            let c = centroids.entry((object, grasp)).or_insert(([0.0; 2], 0));
            c.0 = [c.0[0] + d[0], c.0[1] + d[1]];
            c.1 += 1;
        }
    }
    let tests: Vec<_> = all.iter().filter(|s| s.2).collect();
    assert_eq!(tests.len(), 12);
    let hits = tests
        .iter()
        .filter(|&&&(object, grasp, _, d)| {
            let guess = centroids
                .iter()
                .filter(|((o, _), _)| *o == object)
                .map(|((_, g), (c, n))| (*g, (c[0] / *n as f64 - d[0]).hypot(c[1] / *n as f64 - d[1])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap()
                .0;
            guess == grasp
        })
        .count();
    assert!(hits as f64 >= 0.95 * tests.len() as f64, "{hits} of {} test grasps recovered", tests.len());
    // the rule itself: the sector of Σ v centred on u_k = (cos kπ/2, sin kπ/2), on every sequence
    for &(_, grasp, _, d) in &all {
        let sector = (d[1].atan2(d[0]) / std::f64::consts::FRAC_PI_2).round().rem_euclid(4.0) as usize;
        assert_eq!(sector, grasp, "Σ v's direction {d:?}");
    }
}
