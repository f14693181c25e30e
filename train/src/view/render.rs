//! A still of one frame of a [`Scene`]: the object and the hands from a fixed
//! three-quarter view, in contact colours, rasterised on the CPU with tiny-skia and
//! written as PNG.
//!
//! The camera is orthographic and looks at the centre of the object and of the hands that
//! touch it (others are drawn, but may fall outside) from 45° of
//! azimuth and 30° of elevation about the chosen up axis of the display frame (world or
//! object). Triangles are flat-shaded (two-sided, a light over the camera's shoulder) and
//! drawn far to near (painter's order) at twice the size without anti-aliasing, so shared
//! edges leave no seams; the image is then averaged down 2 × 2.

use crate::run::RunError;
use crate::view::{self, Frame, Rgba, Scene};
use nalgebra::Vector3;
use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Transform};

/// How to render.
#[derive(Clone, Debug)]
pub struct StillOptions {
    /// Scene frame (default: [`Scene::contact_frame`]).
    pub frame: Option<usize>,
    pub width: u32,
    pub height: u32,
    /// The display frame's up direction.
    pub up: [f64; 3],
    pub frame_mode: Frame,
}

impl Default for StillOptions {
    fn default() -> Self {
        StillOptions { frame: None, width: 960, height: 720, up: [0.0, 0.0, 1.0], frame_mode: Frame::World }
    }
}

/// Parses an up axis: `x`, `y`, `z`, `-x`, `-y` or `-z`.
pub fn parse_up(text: &str) -> Result<[f64; 3], String> {
    let (sign, axis) = match text.strip_prefix('-') {
        Some(a) => (-1.0, a),
        None => (1.0, text.strip_prefix('+').unwrap_or(text)),
    };
    let k = match axis {
        "x" => 0,
        "y" => 1,
        "z" => 2,
        _ => return Err(format!("{text:?} is not an axis (x, y, z, -x, -y or -z)")),
    };
    let mut up = [0.0; 3];
    up[k] = sign;
    Ok(up)
}

/// One mesh to draw: vertices in the display frame and per-vertex colours.
struct Mesh<'a> {
    vertices: Vec<Vector3<f64>>,
    colours: Vec<Rgba>,
    faces: &'a [[u32; 3]],
    /// The camera frames it (the object, and the hands that touch it).
    framed: bool,
}

/// The meshes of scene frame `f` in the display frame: the object (coloured by C) and the
/// hands (the generated ones when the scene has them, coloured by w).
fn meshes(scene: &Scene, f: usize, frame: Frame) -> Vec<Mesh<'_>> {
    let pose = &scene.poses[f];
    let place = |p: &[f64; 3]| -> Vector3<f64> {
        let v = Vector3::from(*p);
        match frame {
            Frame::World => pose.rotation * v + pose.translation,
            Frame::Object => v,
        }
    };
    let object = scene.object_vertices(f);
    let contact = scene.object_contact(f, &object);
    let mut out = vec![Mesh {
        vertices: object.iter().map(place).collect(),
        colours: contact.iter().map(|&c| view::contact_colour(view::OBJECT_COLOUR, c)).collect(),
        faces: &scene.object.model.faces,
        framed: true,
    }];
    let (layer, base) = match &scene.generated {
        Some(g) => (&g.2, view::GENERATED_COLOUR),
        None => (scene.truth.as_ref().expect("a scene has hands"), view::HAND_COLOUR),
    };
    for s in 0..2 {
        if let Some(v) = &layer.vertices[s][f] {
            let w = &layer.weight[(f * 2 + s) * schemas::HAND_VERTICES..(f * 2 + s + 1) * schemas::HAND_VERTICES];
            out.push(Mesh {
                vertices: v.iter().map(place).collect(),
                colours: w.iter().map(|&x| view::contact_colour(base, x)).collect(),
                faces: &scene.hand_faces[s],
                framed: w.iter().any(|&x| x > 0.0),
            });
        }
    }
    out
}

/// Renders scene frame `options.frame` (default: the contact frame) as PNG bytes; returns
/// them with the frame drawn.
pub fn still(scene: &Scene, options: &StillOptions) -> Result<(Vec<u8>, usize), RunError> {
    let f = options.frame.unwrap_or_else(|| scene.contact_frame());
    if f >= scene.frames {
        return Err(RunError::Config(format!("--frame {f}: the view has frames 0..{}", scene.frames)));
    }
    if options.width == 0 || options.height == 0 || options.width > 8192 || options.height > 8192 {
        return Err(RunError::Config(format!("image size {}×{} is not in 1..8192", options.width, options.height)));
    }
    let meshes = meshes(scene, f, options.frame_mode);
    // camera: about the object and the hands that touch it (a hand far away would shrink them)
    let all = || meshes.iter().filter(|m| m.framed).flat_map(|m| m.vertices.iter());
    let (mut lo, mut hi) = (Vector3::repeat(f64::INFINITY), Vector3::repeat(f64::NEG_INFINITY));
    for p in all() {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let centre = (lo + hi) / 2.0;
    let radius = all().map(|p| (p - centre).norm()).fold(0.0, f64::max).max(1e-3);
    let up = Vector3::from(options.up).normalize();
    let side = {
        let k = (0..3).min_by(|&a, &b| up[a].abs().total_cmp(&up[b].abs())).expect("3 axes");
        let mut e = Vector3::zeros();
        e[k] = 1.0;
        (e - up * up.dot(&e)).normalize()
    };
    let other = up.cross(&side);
    let (azimuth, elevation) = (45f64.to_radians(), 30f64.to_radians());
    let eye = (side * azimuth.cos() + other * azimuth.sin()) * elevation.cos() + up * elevation.sin();
    let right = up.cross(&eye).normalize();
    let screen_up = eye.cross(&right);
    let light = (eye + screen_up * 0.6 - right * 0.4).normalize();
    const SS: u32 = 2;
    let (w, h) = (options.width * SS, options.height * SS);
    let scale = 0.45 * f64::from(w.min(h)) / radius;
    let project = |p: &Vector3<f64>| -> (f32, f32, f64) {
        let d = p - centre;
        (
            (f64::from(w) / 2.0 + scale * d.dot(&right)) as f32,
            (f64::from(h) / 2.0 - scale * d.dot(&screen_up)) as f32,
            d.dot(&eye),
        )
    };
    // faces, far to near: (depth, screen corners, colour)
    type Face = (f64, [(f32, f32); 3], [u8; 3]);
    let mut faces: Vec<Face> = Vec::new();
    for m in &meshes {
        let projected: Vec<(f32, f32, f64)> = m.vertices.iter().map(project).collect();
        for t in m.faces {
            let [a, b, c] = t.map(|i| i as usize);
            if a.max(b).max(c) >= m.vertices.len() {
                continue;
            }
            let normal = (m.vertices[b] - m.vertices[a]).cross(&(m.vertices[c] - m.vertices[a]));
            let n = normal.norm();
            if n.is_nan() || n <= 0.0 {
                continue;
            }
            let shade = 0.35 + 0.65 * (normal / n).dot(&light).abs();
            let rgb: [u8; 3] = std::array::from_fn(|k| {
                let mean = (m.colours[a][k] + m.colours[b][k] + m.colours[c][k]) / 3.0;
                (mean * shade * 255.0).round().clamp(0.0, 255.0) as u8
            });
            let depth = (projected[a].2 + projected[b].2 + projected[c].2) / 3.0;
            faces.push((depth, [a, b, c].map(|i| (projected[i].0, projected[i].1)), rgb));
        }
    }
    faces.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut big = Pixmap::new(w, h).ok_or_else(|| RunError::Config("image too large".into()))?;
    big.fill(tiny_skia::Color::from_rgba8(250, 250, 252, 255));
    let mut paint = Paint { anti_alias: false, ..Paint::default() };
    for (_, p, rgb) in &faces {
        let mut path = PathBuilder::new();
        path.move_to(p[0].0, p[0].1);
        path.line_to(p[1].0, p[1].1);
        path.line_to(p[2].0, p[2].1);
        path.close();
        let Some(path) = path.finish() else { continue };
        paint.set_color_rgba8(rgb[0], rgb[1], rgb[2], 255);
        big.fill_path(&path, &paint, FillRule::Winding, Transform::identity(), None);
    }
    // 2 × 2 box filter down to the asked size
    let mut small = Pixmap::new(options.width, options.height).ok_or_else(|| RunError::Config("image size".into()))?;
    let src = big.data();
    let dst = small.data_mut();
    for y in 0..options.height as usize {
        for x in 0..options.width as usize {
            for k in 0..4 {
                let at = |dx: usize, dy: usize| u32::from(src[((2 * y + dy) * w as usize + 2 * x + dx) * 4 + k]);
                dst[(y * options.width as usize + x) * 4 + k] =
                    ((at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1) + 2) / 4) as u8;
            }
        }
    }
    let png = small.encode_png().map_err(|e| RunError::Config(format!("PNG encoding: {e}")))?;
    Ok((png, f))
}
