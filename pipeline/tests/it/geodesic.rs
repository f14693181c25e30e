//! Geodesic distances against known answers and an independent exact implementation.

use crate::common;

use common::fixture;
use pipeline::formats::{self, Value};
use pipeline::geometry::geodesic::Surface;
use pipeline::hand::{LoadOptions, ManoModel, Side};

fn hand() -> ManoModel {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model/MANO_RIGHT.pkl");
    ManoModel::load(&path, &LoadOptions { side: Some(Side::Right), ..LoadOptions::default() }).unwrap()
}

#[test]
fn hand_matches_exact_mmp_reference() {
    let model = hand();
    let surface = Surface::new(&model.v_template, &model.faces).unwrap();
    let reference: Value = formats::load(&fixture("geodesic/hand_exact.npz")).unwrap();
    let sources = reference.at().get("sources").unwrap().as_array_i64().unwrap();
    let exact = reference.at().get("distances").unwrap().f64_array("S,778").unwrap();
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let mut count = 0usize;
    for (row, &s) in sources.data.iter().enumerate() {
        let ours = surface.distances_from(s as usize).unwrap();
        for (j, &d) in ours.iter().enumerate() {
            let e = exact.data[row * 778 + j];
            if e > 1e-9 {
                let rel = (d - e).abs() / e;
                worst = worst.max(rel);
                sum += rel;
                count += 1;
            }
        }
    }
    println!("relative error vs exact MMP over {count} pairs: mean {:.3e}, max {:.3e}", sum / count as f64, worst);
    assert!(worst < 1e-9, "max relative error {worst}");
}

/// A grid of (nx+1)×(ny+1) vertices over `point(i, j)`, each cell split into two triangles
/// along alternating diagonals.
fn grid(nx: usize, ny: usize, point: impl Fn(usize, usize) -> [f64; 3]) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let id = |i: usize, j: usize| (j * (nx + 1) + i) as u32;
    let vertices = (0..=ny).flat_map(|j| (0..=nx).map(move |i| (i, j))).map(|(i, j)| point(i, j)).collect();
    let mut faces = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            if (i + j) % 2 == 0 {
                faces.extend([[a, b, c], [a, c, d]]);
            } else {
                faces.extend([[a, b, d], [b, c, d]]);
            }
        }
    }
    (vertices, faces)
}

#[test]
fn flat_square_is_euclidean() {
    let n = 12;
    let (v, f) = grid(n, n, |i, j| [i as f64 / n as f64, j as f64 / n as f64 * 0.7, 0.0]);
    let g = Surface::new(&v, &f).unwrap().all_pairs().unwrap();
    let count = v.len();
    for a in 0..count {
        for b in 0..count {
            let e = ((v[a][0] - v[b][0]).powi(2) + (v[a][1] - v[b][1]).powi(2)).sqrt();
            assert!((g[a * count + b] - e).abs() <= 1e-3 * e + 1e-12, "{a}->{b}: {} vs {e}", g[a * count + b]);
        }
    }
}

#[test]
fn cylinder_side_unrolls_to_a_rectangle() {
    // an open prism of `segments` sides: exact distances are straight lines on the
    // unrolled rectangle (width = chord per side); the smooth cylinder is within 1 %
    let (segments, rings, radius, height) = (48usize, 10usize, 0.5, 1.2);
    let chord = 2.0 * radius * (std::f64::consts::PI / segments as f64).sin();
    let (mut v, mut f) = grid(segments, rings, |i, j| {
        let a = 2.0 * std::f64::consts::PI * i as f64 / segments as f64;
        [radius * a.cos(), height * j as f64 / rings as f64, radius * a.sin()]
    });
    // close the seam: column `segments` is column 0
    let merge = |x: u32| {
        let (i, j) = (x as usize % (segments + 1), x as usize / (segments + 1));
        (j * (segments + 1) + if i == segments { 0 } else { i }) as u32
    };
    for tri in f.iter_mut() {
        for x in tri.iter_mut() {
            *x = merge(*x);
        }
    }
    for j in 0..=rings {
        v[j * (segments + 1) + segments] = [f64::NAN; 3]; // unused duplicates
    }
    let used: Vec<usize> = (0..v.len()).filter(|&k| k % (segments + 1) != segments).collect();
    let mut remap = vec![u32::MAX; v.len()];
    for (new, &old) in used.iter().enumerate() {
        remap[old] = new as u32;
    }
    let v: Vec<[f64; 3]> = used.iter().map(|&k| v[k]).collect();
    let f: Vec<[u32; 3]> =
        f.iter().map(|t| [remap[t[0] as usize], remap[t[1] as usize], remap[t[2] as usize]]).collect();
    let surface = Surface::new(&v, &f).unwrap();
    for source in [0usize, 5 * segments + 7] {
        let d = surface.distances_from(source).unwrap();
        for (target, &got) in d.iter().enumerate() {
            let (si, sj) = (source % segments, source / segments);
            let (ti, tj) = (target % segments, target / segments);
            let steps = si.abs_diff(ti).min(segments - si.abs_diff(ti)) as f64;
            let dh = height * (sj as f64 - tj as f64) / rings as f64;
            let prism = ((steps * chord).powi(2) + dh * dh).sqrt();
            let smooth = ((steps * 2.0 * std::f64::consts::PI * radius / segments as f64).powi(2) + dh * dh).sqrt();
            assert!((got - prism).abs() <= 1e-9 * prism.max(1.0), "{source}->{target}: {got} vs unrolled {prism}");
            assert!((got - smooth).abs() <= 0.01 * smooth + 1e-12, "{source}->{target}: {got} vs cylinder {smooth}");
        }
    }
}

#[test]
fn cube_surface_by_unfolding() {
    // unit cube, each face an n×n grid; vertices are merged by position
    let n = 4usize;
    let mut vertices: Vec<[f64; 3]> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut index = std::collections::HashMap::new();
    let mut vid = |p: [f64; 3], vertices: &mut Vec<[f64; 3]>| -> u32 {
        let key = p.map(|c| (c * 1e6).round() as i64);
        *index.entry(key).or_insert_with(|| {
            vertices.push(p);
            (vertices.len() - 1) as u32
        })
    };
    for axis in 0..3 {
        for side in [0.0, 1.0] {
            let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
            let (mut gv, gf) = grid(n, n, |i, j| {
                let mut p = [0.0; 3];
                p[axis] = side;
                p[u] = i as f64 / n as f64;
                p[w] = j as f64 / n as f64;
                p
            });
            let ids: Vec<u32> = gv.drain(..).map(|p| vid(p, &mut vertices)).collect();
            for t in gf {
                let tri = [ids[t[0] as usize], ids[t[1] as usize], ids[t[2] as usize]];
                faces.push(if side == 0.0 { [tri[0], tri[2], tri[1]] } else { tri });
            }
        }
    }
    let find = |p: [f64; 3]| vertices.iter().position(|q| q.iter().zip(&p).all(|(a, b)| (a - b).abs() < 1e-9)).unwrap();
    let surface = Surface::new(&vertices, &faces).unwrap();
    let cases = [
        ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 5f64.sqrt()), // opposite corners: a 2×1 unfolding
        ([0.5, 0.5, 0.0], [0.5, 0.5, 1.0], 2.0),         // centres of opposite faces
        ([0.5, 0.0, 0.5], [1.0, 0.5, 0.5], 1.0),         // centres of adjacent faces
        ([0.0, 0.0, 0.0], [1.0, 1.0, 0.5], 3.25f64.sqrt()), // bottom then x = 1 face unfold to (1.5, 1)
    ];
    for (a, b, want) in cases {
        let d = surface.distances_from(find(a)).unwrap()[find(b)];
        assert!((d - want).abs() < 1e-9, "{a:?} → {b:?}: {d} vs {want}");
    }
}

#[test]
fn hand_distances_are_a_metric() {
    let model = hand();
    let g = Surface::new(&model.v_template, &model.faces).unwrap().all_pairs().unwrap();
    let n = 778;
    for i in 0..n {
        assert_eq!(g[i * n + i], 0.0);
        for j in 0..n {
            assert_eq!(g[i * n + j], g[j * n + i]);
            assert!(g[i * n + j].is_finite());
        }
    }
    let mut state = 12345u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 33) as usize % n
    };
    for _ in 0..20000 {
        let (a, b, c) = (next(), next(), next());
        assert!(g[a * n + c] <= g[a * n + b] + g[b * n + c] + 1e-12, "triangle inequality {a} {b} {c}");
    }
}
