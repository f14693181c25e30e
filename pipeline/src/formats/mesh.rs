//! Triangle meshes from `.obj` and `.ply` (ASCII and binary), in the file's vertex order
//! (ARCTIC's part labels and GRAB's contact labels index into it). Polygons are split
//! into triangle fans.

use super::error::{Error, Result};
use std::path::Path;

/// A triangle mesh in the file's units and vertex order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f64; 3]>,
    pub faces: Vec<[u32; 3]>,
}

/// Reads `.obj` or `.ply` by extension.
pub fn load(path: &Path) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|error| Error::Io { path: path.to_owned(), error })?;
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let mesh = match ext.as_deref() {
        Some("obj") => read_obj(&bytes),
        Some("ply") => read_ply(&bytes),
        _ => Err(Error::malformed("mesh", "unknown mesh extension (expected .obj or .ply)")),
    };
    mesh.map_err(|e| e.in_file(path))
}

fn fan(polygon: &[u32], faces: &mut Vec<[u32; 3]>) {
    for k in 1..polygon.len().saturating_sub(1) {
        faces.push([polygon[0], polygon[k], polygon[k + 1]]);
    }
}

fn check_indices(faces: &[[u32; 3]], vertex_count: usize, format: &'static str) -> Result<()> {
    if let Some((face, &index)) =
        faces.iter().enumerate().find_map(|(i, f)| f.iter().find(|&&v| v as usize >= vertex_count).map(|v| (i, v)))
    {
        return Err(Error::malformed(format, format!("face {face} uses vertex {index}, the mesh has {vertex_count}")));
    }
    Ok(())
}

/// Wavefront OBJ: `v` and `f` lines (`f a/b/c ...`, negative indices relative).
pub fn read_obj(bytes: &[u8]) -> Result<Mesh> {
    let mut mesh = Mesh::default();
    let mut polygon = Vec::new();
    for (number, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line_no = number + 1;
        let bad = |m: &str| Error::malformed("obj", format!("line {line_no}: {m}"));
        let line = match raw.first() {
            Some(b'v' | b'f') => std::str::from_utf8(raw).map_err(|_| bad("not text"))?,
            _ => continue,
        };
        let mut fields = line.split_ascii_whitespace();
        match fields.next() {
            Some("v") => {
                let mut xyz = [0f64; 3];
                for c in &mut xyz {
                    *c = fields.next().and_then(|t| t.parse().ok()).ok_or_else(|| bad("vertex needs three numbers"))?;
                }
                if xyz.iter().any(|c| !c.is_finite()) {
                    return Err(bad("vertex is not finite"));
                }
                mesh.vertices.push(xyz);
            }
            Some("f") => {
                polygon.clear();
                for token in fields {
                    let index: i64 = token
                        .split('/')
                        .next()
                        .and_then(|t| t.parse().ok())
                        .ok_or_else(|| bad("face index is not an integer"))?;
                    let resolved = match index {
                        i if i > 0 => i - 1,
                        i if i < 0 => mesh.vertices.len() as i64 + i,
                        _ => return Err(bad("face index 0 (OBJ counts from 1)")),
                    };
                    if resolved < 0 || resolved >= mesh.vertices.len() as i64 {
                        return Err(bad(&format!(
                            "face uses vertex {index}, only {} defined so far",
                            mesh.vertices.len()
                        )));
                    }
                    polygon.push(resolved as u32);
                }
                if polygon.len() < 3 {
                    return Err(bad("face with fewer than three vertices"));
                }
                fan(&polygon, &mut mesh.faces);
            }
            _ => {}
        }
    }
    Ok(mesh)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar { name: String, kind: Scalar },
    List { name: String, count: Scalar, item: Scalar },
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Clone, Copy, PartialEq)]
enum Encoding {
    Ascii,
    Little,
    Big,
}

/// Reads values one at a time from the body of a PLY file.
struct Body<'a> {
    bytes: &'a [u8],
    pos: usize,
    encoding: Encoding,
}

impl Body<'_> {
    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn next(&mut self, kind: Scalar) -> Result<f64> {
        if self.encoding == Encoding::Ascii {
            while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            let start = self.pos;
            while self.pos < self.bytes.len() && !self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            if start == self.pos {
                return Err(Error::malformed("ply", "truncated: the body ends before the declared elements"));
            }
            let token = std::str::from_utf8(&self.bytes[start..self.pos]).unwrap_or("");
            return token
                .parse()
                .map_err(|_| Error::malformed("ply", format!("{token:?} at byte {start} is not a number")));
        }
        let n = kind.size();
        if self.remaining() < n {
            return Err(Error::malformed("ply", "truncated: the body ends before the declared elements"));
        }
        let raw = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        let big = self.encoding == Encoding::Big;
        macro_rules! num {
            ($t:ty) => {{
                let arr = raw.try_into().expect("sized");
                if big { <$t>::from_be_bytes(arr) } else { <$t>::from_le_bytes(arr) }
            }};
        }
        Ok(match kind {
            Scalar::I8 => f64::from(raw[0] as i8),
            Scalar::U8 => f64::from(raw[0]),
            Scalar::I16 => f64::from(num!(i16)),
            Scalar::U16 => f64::from(num!(u16)),
            Scalar::I32 => f64::from(num!(i32)),
            Scalar::U32 => f64::from(num!(u32)),
            Scalar::F32 => f64::from(num!(f32)),
            Scalar::F64 => num!(f64),
        })
    }
}

/// Stanford PLY, ASCII or binary: the `vertex` element's `x y z` and the `face`
/// element's `vertex_indices` (or `vertex_index`) list; other elements are skipped.
pub fn read_ply(bytes: &[u8]) -> Result<Mesh> {
    let bad = |m: String| Error::malformed("ply", m);
    if !bytes.starts_with(b"ply\n") && !bytes.starts_with(b"ply\r\n") {
        return Err(bad("not a PLY file (no 'ply' magic line)".into()));
    }
    let marker = b"end_header";
    let header_end =
        bytes.windows(marker.len()).position(|w| w == marker).ok_or_else(|| bad("no end_header line".into()))?;
    let mut body_start = header_end + marker.len();
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) != Some(&b'\n') {
        return Err(bad("end_header is not followed by a newline".into()));
    }
    body_start += 1;
    let header = std::str::from_utf8(&bytes[..header_end]).map_err(|_| bad("header is not text".into()))?;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in header.lines().skip(1) {
        let mut f = line.split_ascii_whitespace();
        match f.next() {
            Some("format") => {
                encoding = Some(match f.next() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::Little,
                    Some("binary_big_endian") => Encoding::Big,
                    other => return Err(bad(format!("unknown format {other:?}"))),
                })
            }
            Some("element") => {
                let name = f.next().ok_or_else(|| bad("element without a name".into()))?.to_owned();
                let count =
                    f.next().and_then(|c| c.parse().ok()).ok_or_else(|| bad(format!("element {name} has no count")))?;
                elements.push(Element { name, count, properties: Vec::new() });
            }
            Some("property") => {
                let element = elements.last_mut().ok_or_else(|| bad("property before any element".into()))?;
                let words: Vec<&str> = f.collect();
                let property = match words.as_slice() {
                    ["list", count, item, name] => Property::List {
                        name: (*name).to_owned(),
                        count: Scalar::parse(count).ok_or_else(|| bad(format!("unknown type {count}")))?,
                        item: Scalar::parse(item).ok_or_else(|| bad(format!("unknown type {item}")))?,
                    },
                    [kind, name] => Property::Scalar {
                        name: (*name).to_owned(),
                        kind: Scalar::parse(kind).ok_or_else(|| bad(format!("unknown type {kind}")))?,
                    },
                    _ => return Err(bad(format!("bad property line {line:?}"))),
                };
                element.properties.push(property);
            }
            _ => {}
        }
    }
    let encoding = encoding.ok_or_else(|| bad("no format line".into()))?;
    let mut body = Body { bytes, pos: body_start, encoding };
    let mut mesh = Mesh::default();
    let mut polygon = Vec::new();
    for element in &elements {
        // Each record takes at least one byte (binary: the fixed part; ASCII: a digit).
        let min_record: usize = if encoding == Encoding::Ascii {
            1
        } else {
            element
                .properties
                .iter()
                .map(|p| match p {
                    Property::Scalar { kind, .. } => kind.size(),
                    Property::List { count, .. } => count.size(),
                })
                .sum::<usize>()
                .max(1)
        };
        if element.count > body.remaining() / min_record {
            return Err(bad(format!(
                "element {} declares {} records, more than the file can hold",
                element.name, element.count
            )));
        }
        let is_vertex = element.name == "vertex";
        let is_face = element.name == "face";
        let position = |axis: &str| {
            element.properties.iter().position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
        };
        let xyz = [position("x"), position("y"), position("z")];
        if is_vertex && xyz.iter().any(Option::is_none) {
            return Err(bad("vertex element lacks x, y or z".into()));
        }
        if is_vertex {
            mesh.vertices.reserve(element.count);
        }
        for record in 0..element.count {
            let mut vertex = [0f64; 3];
            for (index, property) in element.properties.iter().enumerate() {
                match property {
                    Property::Scalar { kind, .. } => {
                        let v = body.next(*kind)?;
                        if is_vertex {
                            for (axis, slot) in xyz.iter().enumerate() {
                                if *slot == Some(index) {
                                    vertex[axis] = v;
                                }
                            }
                        }
                    }
                    Property::List { name, count, item } => {
                        let n = body.next(*count)?;
                        if !(0.0..=f64::from(u16::MAX)).contains(&n) || n.fract() != 0.0 {
                            return Err(bad(format!("{} {record}: list length {n} is not plausible", element.name)));
                        }
                        let take = is_face && (name == "vertex_indices" || name == "vertex_index");
                        polygon.clear();
                        for _ in 0..n as usize {
                            let v = body.next(*item)?;
                            if take {
                                if v < 0.0 || v.fract() != 0.0 || v > f64::from(u32::MAX) {
                                    return Err(bad(format!("face {record}: index {v} is not a vertex index")));
                                }
                                polygon.push(v as u32);
                            }
                        }
                        if take {
                            if polygon.len() < 3 {
                                return Err(bad(format!("face {record} has fewer than three vertices")));
                            }
                            fan(&polygon, &mut mesh.faces);
                        }
                    }
                }
            }
            if is_vertex {
                if vertex.iter().any(|c| !c.is_finite()) {
                    return Err(bad(format!("vertex {record} is not finite")));
                }
                mesh.vertices.push(vertex);
            }
        }
    }
    check_indices(&mesh.faces, mesh.vertices.len(), "ply")?;
    Ok(mesh)
}
