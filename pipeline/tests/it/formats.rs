//! Readers against files written by numpy, pickle, scipy and zipfile (see
//! data/make_fixtures.py); expected values come from the same script's numpy.

use crate::common;

use common::{assert_close, bytes, expected, f64s, fixture};
use pipeline::formats::inspect::{InspectOptions, inspect_file};
use pipeline::formats::{self, ArrayData, Error, Kind, PickleOptions, Value, mesh, npy, npz, torch};

#[test]
fn every_plain_dtype_in_both_orders() {
    let facts = expected();
    let cases = facts["npy"].as_array().unwrap();
    assert_eq!(cases.len(), 40, "20 dtypes × C/F");
    for case in cases {
        let file = case["file"].as_str().unwrap();
        let array = npy::read(&bytes(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let descr = case["descr"].as_str().unwrap();
        let kind = match &descr[1..2] {
            "f" => Kind::Float,
            "i" => Kind::Int,
            "u" => Kind::UInt,
            "b" => Kind::Bool,
            other => panic!("unexpected kind {other}"),
        };
        assert_eq!(array.dtype.kind, kind, "{file}");
        assert_eq!(array.dtype.itemsize, descr[2..].parse::<usize>().unwrap(), "{file}");
        assert_eq!(array.dtype.big_endian, descr.starts_with('>'), "{file}");
        assert_eq!(array.fortran_order, case["fortran"].as_bool().unwrap(), "{file}");
        let shape: Vec<usize> =
            case["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        assert_eq!(array.shape, shape, "{file}");
        let values: Vec<f64> = (0..array.len()).map(|i| array.data.get_f64(i).unwrap()).collect();
        assert_close(&values, &f64s(&case["values"]), 0.0, file);
    }
}

#[test]
fn strings_scalars_empty_and_versions() {
    let facts = expected();
    for (file, want) in facts["strings"].as_object().unwrap() {
        let array = npy::read(&bytes(file)).unwrap();
        let got: Vec<String> = match &array.data {
            ArrayData::Str(v) => v.clone(),
            ArrayData::Bytes(v) => v.iter().map(|b| String::from_utf8(b.clone()).unwrap()).collect(),
            other => panic!("{file}: {other:?}"),
        };
        let want: Vec<String> = want.as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_owned()).collect();
        assert_eq!(got, want, "{file}");
    }
    let scalar = Value::Array(npy::read(&bytes("npy/scalar_0d.npy")).unwrap());
    assert_eq!(scalar.at().as_f64().unwrap(), 2.5);
    let empty = npy::read(&bytes("npy/empty.npy")).unwrap();
    assert_eq!((empty.shape.clone(), empty.len()), (vec![0, 3], 0));
    let cube = Value::Array(npy::read(&bytes("npy/fortran_3d.npy")).unwrap());
    let t = cube.at().i64_array("2,3,4").unwrap();
    let want: Vec<i64> = facts["fortran_3d"].as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect();
    assert_eq!(t.data, want);
    for v in ["npy/version_2.npy", "npy/version_3.npy"] {
        let a = Value::Array(npy::read(&bytes(v)).unwrap());
        assert_eq!(a.at().f64_array("5").unwrap().data, vec![0.0, 1.0, 2.0, 3.0, 4.0], "{v}");
    }
}

#[test]
fn object_arrays_and_path_errors() {
    let value = formats::load(&fixture("npy/object_dict.npy")).unwrap();
    let root = value.at();
    let pose = root.get("right").unwrap().get("pose").unwrap().f64_array("T,45").unwrap();
    assert_eq!(pose.shape, vec![4, 45]);
    assert!(pose.data.iter().all(|&x| x == 0.25));
    let trans = root.get("right").unwrap().get("trans").unwrap().f64_array("T,3").unwrap();
    assert_close(&trans.data, &(0..12).map(|i| f64::from(i) / 10.0).collect::<Vec<_>>(), 1e-15, "trans");
    let err = root.get("left").unwrap().get("pose").unwrap().f64_array("T,45").unwrap_err();
    assert_eq!(err.to_string(), "left.pose: expected float array of shape (T,45), found int32 (4, 44)");
    let err = root.get("left").unwrap().get("trans").unwrap_err();
    assert_eq!(err.to_string(), "left: no key \"trans\" (has rot, pose)");
    // the same T must bind consistently
    let err = root.get("right").unwrap().get("pose").unwrap().f64_array("T,T").unwrap_err();
    assert!(err.to_string().contains("of shape (T,T)"), "{err}");

    let mixed = formats::load(&fixture("npy/object_1d.npy")).unwrap();
    let m = mixed.at();
    assert_eq!(m.index(0).unwrap().as_str().unwrap(), "text");
    assert_eq!(m.index(1).unwrap().as_i64().unwrap(), 7);
    assert_eq!(m.index(2).unwrap().as_array_i64().unwrap().data, vec![0, 1, 2]);
    assert_eq!(m.index(3).unwrap_err().to_string(), "<root>: no element 3 (has 3 elements)");
}

#[test]
fn npz_stored_and_deflated() {
    let facts = expected();
    assert_eq!(facts["npz_stored_methods"], serde_json::json!([0]));
    assert_eq!(facts["npz_deflated_methods"], serde_json::json!([8]));
    for file in ["npz/stored.npz", "npz/deflated.npz"] {
        let members = npz::read(&bytes(file)).unwrap();
        let names: Vec<&str> = members.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["framerate", "n_comps", "gender", "rhand", "table"], "{file}");
        let value = formats::load(&fixture(file)).unwrap();
        let at = value.at();
        assert_eq!(at.get("framerate").unwrap().as_f64().unwrap(), 120.0);
        assert_eq!(at.get("n_comps").unwrap().as_i64().unwrap(), 24);
        assert_eq!(at.get("gender").unwrap().as_str().unwrap(), "male");
        let transl = at.get("rhand").unwrap().get("params").unwrap().get("transl").unwrap().f64_array("T,3").unwrap();
        assert_eq!(transl.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(at.get("rhand").unwrap().get("vtemp").unwrap().as_str().unwrap(), "tools/x.ply");
        assert_eq!(at.get("table").unwrap().f64_array("3,2").unwrap().data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }
}

fn with_thing() -> PickleOptions {
    PickleOptions { extra_classes: vec!["fixtures.Thing".into()], ..PickleOptions::default() }
}

#[test]
fn pickle_protocols_2_to_5() {
    let facts = expected();
    let tree = &facts["tree"];
    for protocol in 2..=5 {
        let file = format!("pickle/tree_p{protocol}.pkl");
        let raw = bytes(&file);
        assert_eq!(raw[1], protocol, "{file} protocol byte");
        let err = formats::pickle::parse(&raw).unwrap_err();
        assert!(
            matches!(&err, Error::UnknownGlobal { module, name } if module == "fixtures" && name == "Thing"),
            "{err}"
        );

        let value = formats::pickle::parse_with(&raw, &with_thing(), None).unwrap_or_else(|e| panic!("{file}: {e}"));
        let at = value.at();
        assert_eq!(at.keys()[0], "none", "{file}: order kept");
        assert_eq!(at.get("none").unwrap().value(), &Value::None);
        assert_eq!(at.get("flags").unwrap().value(), &Value::Tuple(vec![Value::Bool(true), Value::Bool(false)]));
        assert_eq!(at.get("int").unwrap().as_i64().unwrap(), tree["int"].as_i64().unwrap());
        let big: Vec<String> = match at.get("big").unwrap().value() {
            Value::List(items) => items
                .iter()
                .map(|b| match b {
                    Value::BigInt(b) => b.to_string(),
                    other => panic!("{other:?}"),
                })
                .collect(),
            other => panic!("{other:?}"),
        };
        assert_eq!(big, [tree["big"][0].as_str().unwrap(), tree["big"][1].as_str().unwrap()]);
        assert_eq!(at.get("float").unwrap().as_f64().unwrap(), 0.1);
        assert_eq!(at.get("bytes").unwrap().value(), &Value::Bytes(b"\x00\xffraw".to_vec()));
        assert_eq!(at.get("str").unwrap().as_str().unwrap(), tree["str"].as_str().unwrap());
        assert_eq!(at.get("set").unwrap().value(), &Value::Set(vec![Value::Int(1), Value::Int(2), Value::Int(3)]));
        assert_eq!(at.get("frozenset").unwrap().value(), &Value::Set(vec![Value::Str("a".into())]));
        assert_eq!(at.get("ordered").unwrap().keys(), ["b", "a"]);
        assert_eq!(at.get("f4").unwrap().f64_array("2,3").unwrap().data, f64s(&tree["f4"]));
        assert_eq!(at.get("f8_fortran").unwrap().f64_array("2,3").unwrap().data, f64s(&tree["f8_fortran"]));
        assert_eq!(at.get("i8_be").unwrap().as_array_i64().unwrap().data, vec![0, 1, 2]);
        assert_eq!(at.get("scalar_f8").unwrap().as_f64().unwrap(), 1.5);
        assert_eq!(at.get("scalar_i4").unwrap().as_i64().unwrap(), -7);
        let csc = at.get("csc").unwrap();
        assert_eq!(csc.as_csc().unwrap().to_dense(), f64s(&tree["csc_dense"]));
        assert_eq!(csc.f64_array("3,3").unwrap().data, f64s(&tree["csc_dense"]));
        let shared = at.get("shared").unwrap();
        assert_eq!(shared.index(0).unwrap().value(), shared.index(1).unwrap().value());
        let thing = at.get("object").unwrap();
        assert!(matches!(thing.value(), Value::Object(o) if o.class == "fixtures.Thing"));
        assert_eq!(thing.get("name").unwrap().as_str().unwrap(), "thing");
        assert_eq!(thing.get("values").unwrap().len().unwrap(), 3);
    }
}

#[test]
fn copyreg_reconstructor_and_reduce_of_an_allowed_class() {
    let options = PickleOptions {
        extra_classes: vec!["fixtures.Old".into(), "fixtures.Called".into()],
        ..PickleOptions::default()
    };
    let old = formats::pickle::parse_with(&bytes("pickle/reconstructor_p1.pkl"), &options, None).unwrap();
    let old = old.at().get("old").unwrap();
    assert!(matches!(old.value(), Value::Object(o) if o.class == "fixtures.Old"), "{:?}", old.value());
    assert_eq!(old.get("kind").unwrap().as_str().unwrap(), "reconstructed");
    let called = formats::pickle::parse_with(&bytes("pickle/reconstructor_p2.pkl"), &options, None).unwrap();
    let Value::Object(o) = called.at().get("called").unwrap().value().clone() else { panic!("not an object") };
    assert_eq!(o.class, "fixtures.Called");
    assert_eq!(o.args, vec![Value::Int(1), Value::Str("two".into())]);
    assert_eq!(called.at().get("called").unwrap().get("extra").unwrap().as_f64().unwrap(), 3.5);
    // protocol 1 has no PROTO opcode: `load` still knows a .pkl by its extension
    assert!(formats::load(&fixture("pickle/reconstructor_p1.pkl")).unwrap_err().to_string().contains("fixtures.Old"));
}

#[test]
fn unknown_global_is_named_and_refused() {
    let err = formats::load(&fixture("pickle/unknown_global.pkl")).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("unknown_global.pkl"), "{text}");
    assert!(text.contains("system` is not on the allow-list"), "{text}");
}

#[test]
fn py2_strings_are_latin1() {
    let value = formats::load(&fixture("pickle/py2_strings.pkl")).unwrap();
    assert_eq!(value.at().get("name").unwrap().as_str().unwrap(), "caf\u{e9}");
    assert_eq!(value.at().get("data").unwrap().f64_array("4").unwrap().data, vec![0.0, 1.0, 2.0, 3.0]);
}

#[test]
fn torch_archive_views() {
    let facts = expected();
    let value = torch::read(&bytes("torch/torch_layout.pt")).unwrap();
    let data = value.at().get("ZY2021_C11_N08_T4").unwrap().get("data").unwrap();
    assert_eq!(data.get("length").unwrap().as_i64().unwrap(), 3);
    assert_eq!(data.get("name").unwrap().as_str().unwrap(), "pliers");
    assert!(data.opt_some("global_rot").is_none());
    for (key, spec) in [("hand_theta", "3,4"), ("transposed", "4,3"), ("offset_view", "2,3"), ("doubles", "5")] {
        let t = data.get(key).unwrap().f64_array(spec).unwrap_or_else(|e| panic!("{e}"));
        assert_close(&t.data, &f64s(&facts["torch"][key]), 0.0, key);
    }
    assert_eq!(data.get("hand_theta").unwrap().array().unwrap().dtype.itemsize, 4);
    let ints = data.get("ints").unwrap().as_array_i64().unwrap();
    assert_eq!(ints.data, vec![-2, -1, 0, 1, 2]);
}

fn faces3(v: &serde_json::Value) -> Vec<[u32; 3]> {
    v.as_array().unwrap().iter().map(f64s).map(|f| [f[0] as u32, f[1] as u32, f[2] as u32]).collect()
}

#[test]
fn meshes_keep_vertex_order() {
    let facts = expected();
    let obj = mesh::load(&fixture("mesh/quad.obj")).unwrap();
    assert_eq!(obj.vertices, common::rows3(&facts["obj"]["vertices"]));
    let faces = faces3(&facts["obj"]["faces"]);
    assert_eq!(obj.faces, faces);
    let ply_faces = faces3(&facts["ply"]["faces"]);
    for file in ["mesh/tet_ascii.ply", "mesh/tet_le.ply", "mesh/tet_be.ply"] {
        let ply = mesh::load(&fixture(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(ply.vertices, common::rows3(&facts["ply"]["vertices"]), "{file}");
        assert_eq!(ply.faces, ply_faces, "{file}");
    }
}

#[test]
fn inspect_describes_every_fixture() {
    let options = InspectOptions::default();
    let text = inspect_file(&fixture("mano/mano_py2.pkl"), None, &options).unwrap();
    assert!(text.contains("pickle, protocol 2"), "{text}");
    assert!(text.contains("shapedirs: object chumpy.reordering.Select → float64 (60, 3, 10)"), "{text}");
    assert!(text.contains("kintree_table: ndarray int64 (2, 16) (stored Fortran order) [4294967295, 0, 1"), "{text}");
    let text = inspect_file(&fixture("pickle/unknown_global.pkl"), None, &options).unwrap();
    assert!(text.contains("globals outside the allow-list") && text.contains("system"), "{text}");
    let text = inspect_file(&fixture("torch/torch_layout.pt"), Some("ZY2021_C11_N08_T4.data.ints"), &options).unwrap();
    assert!(text.contains("ZY2021_C11_N08_T4.data.ints: ndarray int64 (5,) [-2, -1, 0, 1, 2]"), "{text}");
    let text = inspect_file(&fixture("npy/object_1d.npy"), Some("2"), &options).unwrap();
    assert!(text.contains("[2]: ndarray int32 (3,) [0, 1, 2]"), "{text}");
    for dir in ["npy", "npz", "pickle", "torch", "mano", "mesh"] {
        for entry in std::fs::read_dir(fixture(dir)).unwrap() {
            let path = entry.unwrap().path();
            inspect_file(&path, None, &options).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        }
    }
}
