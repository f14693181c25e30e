//! A structure dump of any supported file: keys, classes, dtypes, shapes and a few
//! values, as `pickletools`/`np.load` would let a user look, without executing anything.

use super::access::At;
use super::array::{ArrayData, NdArray, shape_str};
use super::error::{Error, Result};
use super::pickle::is_allowed;
use super::value::Value;
use super::{Container, PickleOptions, mesh};
use std::fmt::Write;
use std::path::Path;

/// How much to show.
#[derive(Clone, Debug)]
pub struct InspectOptions {
    /// Levels below the selected value to expand.
    pub max_depth: usize,
    /// Items of a list/dict to list before "… N more".
    pub max_items: usize,
    /// Array elements to print.
    pub max_values: usize,
}

impl Default for InspectOptions {
    fn default() -> Self {
        InspectOptions { max_depth: 8, max_items: 24, max_values: 6 }
    }
}

/// Describes the file at `path`, optionally only the part at `select` (`a.b.0.c`).
pub fn inspect_file(path: &Path, select: Option<&str>, options: &InspectOptions) -> Result<String> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    if matches!(ext.as_deref(), Some("obj" | "ply")) {
        let m = mesh::load(path)?;
        return Ok(format!(
            "{}: {} mesh, {} vertices, {} triangles\n",
            path.display(),
            ext.unwrap_or_default(),
            m.vertices.len(),
            m.faces.len()
        ));
    }
    let bytes = super::read_file(path)?;
    // Permissive: unknown classes are shown (as data) rather than refused; nothing runs.
    let permissive = PickleOptions { permissive: true, ..PickleOptions::default() };
    let (container, value) = super::read_named(path, &bytes, &permissive)?;
    let mut out = String::new();
    let extra = match (container, bytes.first(), bytes.get(1)) {
        (Container::Pickle, Some(0x80), Some(p)) => format!(", protocol {p}"),
        (Container::Pickle, _, _) => ", protocol 0 or 1".to_owned(),
        _ => String::new(),
    };
    writeln!(out, "{}: {}{extra}, {} bytes", path.display(), container.name(), bytes.len()).expect("string");
    let mut unknown = Vec::new();
    collect_unknown_classes(&value, &mut unknown);
    if !unknown.is_empty() {
        writeln!(
            out,
            "note: globals outside the allow-list, shown as data here, refused by the readers: {}",
            unknown.join(", ")
        )
        .expect("string");
    }
    let at = select_path(&value, select.unwrap_or("")).map_err(|e| e.in_file(path))?;
    describe(at.value(), at.path(), 0, options, &mut out);
    Ok(out)
}

/// Walks `a.b.0.c` from the root: dict keys, object attributes, list indices, int keys.
pub fn select_path<'a>(value: &'a Value, path: &str) -> Result<At<'a>> {
    let mut at = value.at();
    for step in path.split('.').filter(|s| !s.is_empty()) {
        at = match at.opt(step) {
            Some(next) => next,
            None => match step.parse::<i64>() {
                Ok(i) => at
                    .get_int_key(i)
                    .or_else(|_| usize::try_from(i).map_err(|_| bad_step(&at, step)).and_then(|u| at.index(u)))?,
                Err(_) => at.get(step)?,
            },
        };
    }
    Ok(at)
}

fn collect_unknown_classes(v: &Value, out: &mut Vec<String>) {
    let mut note = |class: &str| {
        if !is_allowed(class, &PickleOptions::default()) && !out.iter().any(|c| c == class) {
            out.push(class.to_owned());
        }
    };
    match v {
        Value::Class(c) => note(c),
        Value::Object(o) => {
            note(&o.class);
            o.args.iter().chain(&o.list_items).chain(o.state.iter()).for_each(|x| collect_unknown_classes(x, out));
            o.dict_items.iter().for_each(|(k, x)| {
                collect_unknown_classes(k, out);
                collect_unknown_classes(x, out);
            });
        }
        Value::Tuple(items) | Value::List(items) | Value::Set(items) => {
            items.iter().for_each(|x| collect_unknown_classes(x, out))
        }
        Value::Dict(items) => items.iter().for_each(|(k, x)| {
            collect_unknown_classes(k, out);
            collect_unknown_classes(x, out);
        }),
        Value::Array(NdArray { data: ArrayData::Object(items), .. }) => {
            items.iter().for_each(|x| collect_unknown_classes(x, out))
        }
        _ => {}
    }
}

fn bad_step(at: &At<'_>, step: &str) -> Error {
    Error::Missing { path: at.path().to_owned(), key: step.to_owned(), available: at.keys().join(", ") }
}

fn indent(out: &mut String, depth: usize) {
    for _ in 0..depth {
        out.push_str("  ");
    }
}

fn key_label(k: &Value) -> String {
    match k {
        Value::Str(s) => s.clone(),
        Value::Bytes(b) => format!("b{:?}", String::from_utf8_lossy(b)),
        Value::Int(i) => i.to_string(),
        other => format!("<{}>", other.kind_name()),
    }
}

fn scalar_text(v: &Value) -> Option<String> {
    Some(match v {
        Value::None => "None".into(),
        Value::Bool(b) => {
            if *b {
                "True".into()
            } else {
                "False".into()
            }
        }
        Value::Int(i) => i.to_string(),
        Value::BigInt(b) => format!("{b} (big int)"),
        Value::Float(f) => format!("{f}"),
        Value::Str(s) if s.chars().count() <= 80 => format!("{s:?}"),
        Value::Str(s) => {
            format!("str of {} characters: {:?}…", s.chars().count(), s.chars().take(40).collect::<String>())
        }
        Value::Bytes(b) => format!("bytes ({}): b\"{}\"", b.len(), b[..b.len().min(24)].escape_ascii()),
        Value::Class(c) => format!("class {c}"),
        Value::Dtype(d) => format!("dtype {}", d.name()),
        Value::Recursive(c) => format!("<reference back to the enclosing {c}>"),
        _ => return None,
    })
}

fn array_values(a: &NdArray, max: usize) -> String {
    let n = a.len().min(max);
    let mut items: Vec<String> = match &a.data {
        ArrayData::Str(v) => v.iter().take(n).map(|s| format!("{s:?}")).collect(),
        ArrayData::Bytes(v) => v.iter().take(n).map(|b| format!("b{:?}", String::from_utf8_lossy(b))).collect(),
        ArrayData::Object(_) => return String::new(),
        ArrayData::F32(v) => v.iter().take(n).map(|x| format!("{x}")).collect(),
        ArrayData::F64(v) => v.iter().take(n).map(|x| format!("{x}")).collect(),
        ArrayData::Bool(v) => v.iter().take(n).map(|x| if *x { "True".into() } else { "False".into() }).collect(),
        data => (0..n).map(|i| data.get_int(i).map_or_else(String::new, |x| x.to_string())).collect(),
    };
    if a.len() > n {
        items.push("…".into());
    }
    format!(" [{}]", items.join(", "))
}

fn describe(v: &Value, label: &str, depth: usize, o: &InspectOptions, out: &mut String) {
    indent(out, depth);
    if let Some(text) = scalar_text(v) {
        writeln!(out, "{label}: {text}").expect("string");
        return;
    }
    let stop = depth >= o.max_depth;
    match v {
        Value::Array(a) => {
            let mut notes = String::new();
            if a.fortran_order {
                notes.push_str(" (stored Fortran order)");
            }
            if let Some(sub) = &a.subclass {
                write!(notes, " ({sub})").expect("string");
            }
            if let ArrayData::Object(items) = &a.data {
                writeln!(out, "{label}: ndarray object {}{notes}", shape_str(&a.shape)).expect("string");
                if !stop {
                    list_items(items, depth, o, out);
                }
            } else {
                writeln!(out, "{label}: ndarray {}{notes}{}", a.describe(), array_values(a, o.max_values))
                    .expect("string");
            }
        }
        Value::Tuple(items) | Value::List(items) | Value::Set(items) => {
            let kind = match v {
                Value::Tuple(_) => "tuple",
                Value::List(_) => "list",
                _ => "set",
            };
            let all_scalar =
                items.iter().all(|i| matches!(i, Value::Int(_) | Value::Float(_) | Value::Bool(_) | Value::None));
            if all_scalar && items.len() <= 16 {
                let parts: Vec<String> = items.iter().filter_map(scalar_text).collect();
                writeln!(out, "{label}: {kind} ({})", parts.join(", ")).expect("string");
            } else {
                writeln!(out, "{label}: {kind} of {}", items.len()).expect("string");
                if !stop {
                    list_items(items, depth, o, out);
                }
            }
        }
        Value::Dict(items) => {
            writeln!(out, "{label}: dict of {}", items.len()).expect("string");
            if !stop {
                dict_items(items, depth, o, out);
            }
        }
        Value::Object(obj) => {
            let resolved = v.at().array().ok();
            let summary = match &resolved {
                Some(a) => format!(" → {}{}", a.describe(), array_values(a, o.max_values)),
                None => String::new(),
            };
            writeln!(out, "{label}: object {}{summary}", obj.class).expect("string");
            if stop {
                return;
            }
            if !obj.args.is_empty() {
                describe(&Value::Tuple(obj.args.clone()), "args", depth + 1, o, out);
            }
            match &obj.state {
                Some(Value::Dict(items)) => {
                    indent(out, depth + 1);
                    writeln!(out, "state: dict of {}", items.len()).expect("string");
                    dict_items(items, depth + 1, o, out);
                }
                Some(state) => describe(state, "state", depth + 1, o, out),
                None => {}
            }
            if !obj.list_items.is_empty() {
                describe(&Value::List(obj.list_items.clone()), "items", depth + 1, o, out);
            }
            if !obj.dict_items.is_empty() {
                describe(&Value::Dict(obj.dict_items.clone()), "items", depth + 1, o, out);
            }
        }
        _ => unreachable!("scalars handled above"),
    }
}

fn list_items(items: &[Value], depth: usize, o: &InspectOptions, out: &mut String) {
    for (i, item) in items.iter().take(o.max_items).enumerate() {
        describe(item, &format!("[{i}]"), depth + 1, o, out);
    }
    if items.len() > o.max_items {
        indent(out, depth + 1);
        writeln!(out, "… {} more", items.len() - o.max_items).expect("string");
    }
}

fn dict_items(items: &[(Value, Value)], depth: usize, o: &InspectOptions, out: &mut String) {
    for (k, v) in items.iter().take(o.max_items) {
        describe(v, &key_label(k), depth + 1, o, out);
    }
    if items.len() > o.max_items {
        indent(out, depth + 1);
        writeln!(out, "… {} more keys", items.len() - o.max_items).expect("string");
    }
}
