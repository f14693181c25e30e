//! Hostile and broken input: every case is an `Err` with a clear message, never a panic,
//! never an allocation the file does not justify.

use crate::common;

use common::{bytes, fixture};
use pipeline::formats::{self, Error, PickleOptions, Value, mesh, npy, npz, pickle, torch};

/// Every strict prefix of each small fixture must fail cleanly (and not panic).
#[test]
fn truncated_at_every_offset() {
    let strict = [
        "npy/le_f8_C.npy",
        "npy/be_i4_F.npy",
        "npy/unicode.npy",
        "npy/object_dict.npy",
        "npy/object_1d.npy",
        "npz/stored.npz",
        "npz/deflated.npz",
        "pickle/tree_p2.pkl",
        "pickle/tree_p3.pkl",
        "pickle/tree_p4.pkl",
        "pickle/tree_p5.pkl",
        "pickle/py2_strings.pkl",
        "torch/torch_layout.pt",
    ];
    let options = PickleOptions { extra_classes: vec!["fixtures.Thing".into()], ..PickleOptions::default() };
    for file in strict {
        let full = bytes(file);
        assert!(formats::read(&full, &options).is_ok(), "{file} whole");
        for cut in 0..full.len() {
            let result = formats::read(&full[..cut], &options);
            assert!(result.is_err(), "{file} cut at {cut} of {} was accepted", full.len());
        }
    }
    // Binary PLY: any prefix loses declared records. (OBJ and ASCII PLY prefixes can
    // be valid files; they only must not panic.)
    for file in ["mesh/tet_le.ply", "mesh/tet_be.ply"] {
        let full = bytes(file);
        for cut in 0..full.len() {
            assert!(mesh::read_ply(&full[..cut]).is_err(), "{file} cut at {cut}");
        }
    }
    for file in ["mesh/tet_ascii.ply", "mesh/quad.obj"] {
        let full = bytes(file);
        for cut in 0..full.len() {
            let _ = mesh::read_ply(&full[..cut]);
            let _ = mesh::read_obj(&full[..cut]);
        }
    }
}

fn npy_with_header(header: &str, payload: &[u8]) -> Vec<u8> {
    let mut h = header.to_owned();
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(payload);
    out
}

#[test]
fn npy_lies_and_wrong_magic() {
    let mut wrong = bytes("npy/le_f8_C.npy");
    wrong[0] = b'X';
    assert!(npy::read(&wrong).unwrap_err().to_string().contains("wrong magic"));
    assert!(formats::detect(b"hello world").is_err());

    // shape (2, 3) → (9, 3): more than the payload
    let good = bytes("npy/le_f8_C.npy");
    let mut lying = good.clone();
    let at = good.windows(6).position(|w| w == b"(2, 3)").expect("shape in header");
    lying[at + 1] = b'9';
    let err = npy::read(&lying).unwrap_err().to_string();
    assert!(err.contains("declares float64 (9, 3) (216 bytes) but the payload has 48 bytes"), "{err}");

    // a declared 1 TiB array in a tiny file: refused before any allocation
    let tera = npy_with_header("{'descr': '<f8', 'fortran_order': False, 'shape': (137438953472,), }", &[0; 64]);
    let err = npy::read(&tera).unwrap_err().to_string();
    assert!(err.contains("but the payload has 64 bytes"), "{err}");
    // overflowing shapes
    let huge = npy_with_header(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296, 4294967296), }",
        &[],
    );
    assert!(npy::read(&huge).unwrap_err().to_string().contains("more elements than can exist"));
    // header length beyond the file, unknown dtypes, structured dtypes, junk headers
    let mut short = good.clone();
    short[8] = 0xff;
    short[9] = 0xff;
    assert!(npy::read(&short).unwrap_err().to_string().contains("truncated"));
    for header in [
        "{'descr': '<c16', 'fortran_order': False, 'shape': (1,), }",
        "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1,), }",
        "{'descr': '<f8', 'fortran_order': 'no', 'shape': (1,), }",
        "{'descr': '<f8', 'shape': (1,), }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (-1,), }",
        "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
        "not a dict",
    ] {
        assert!(npy::read(&npy_with_header(header, &[0; 16])).is_err(), "{header}");
    }
    // found by the fuzzer: a zero-width dtype with a huge shape needs no payload bytes
    let err = npy::read(&bytes("fuzz/npy-zero-width-huge-shape.npy")).unwrap_err().to_string();
    assert!(err.contains("zero-width elements; refusing"), "{err}");
    // invalid UTF-32 (a surrogate) in a <U array
    let bad_unicode =
        npy_with_header("{'descr': '<U1', 'fortran_order': False, 'shape': (1,), }", &0xD800u32.to_le_bytes());
    assert!(npy::read(&bad_unicode).unwrap_err().to_string().contains("not valid UTF-32"));
    // object payload whose pickle is an int, or whose shape disagrees
    let not_array = npy_with_header("{'descr': '|O', 'fortran_order': False, 'shape': (), }", b"\x80\x02K\x05.");
    assert!(npy::read(&not_array).unwrap_err().to_string().contains("not an ndarray"));
}

fn pickle_err(bytes: &[u8]) -> String {
    pickle::parse(bytes).expect_err("must fail").to_string()
}

#[test]
fn pickle_attacks() {
    // unknown globals, in both opcodes
    assert_eq!(
        pickle_err(b"\x80\x02cos\nsystem\nq\x00."),
        "pickle: global `os.system` is not on the allow-list (nothing was executed; allow it explicitly only if it is plain data)"
    );
    assert!(pickle_err(b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93.").contains("builtins.eval"));
    assert!(pickle_err(b"\x80\x02c__builtin__\ngetattr\n.").contains("__builtin__.getattr"));
    // 10 000-deep nesting: ']' × N then 'a' × (N − 1)
    let n = 10_000;
    let mut deep = b"\x80\x02".to_vec();
    deep.extend(std::iter::repeat_n(b']', n));
    deep.extend(std::iter::repeat_n(b'a', n - 1));
    deep.push(b'.');
    assert!(pickle_err(&deep).contains("nesting deeper than"));
    // memo bomb: L_k = [L_{k-1}, L_{k-1}], 2^60 leaves
    let mut bomb = b"\x80\x02]q\x00".to_vec();
    for k in 1u8..=60 {
        bomb.extend_from_slice(&[b']', b'(', b'h', k - 1, b'h', k - 1, b'e', b'q', k]);
    }
    bomb.push(b'.');
    assert!(pickle_err(&bomb).contains("expands far beyond its size"));
    // a list that contains itself: the cycle is cut with a marker, the tree stays finite
    let cyclic = pickle::parse(b"\x80\x02]q\x00h\x00a.").unwrap();
    assert_eq!(cyclic, Value::List(vec![Value::Recursive("list".into())]));
    // lengths beyond the input: BINBYTES8 of 1 TiB, BINUNICODE of 4 GiB
    assert!(pickle_err(b"\x80\x04\x8e\x00\x00\x00\x00\x00\x01\x00\x00").contains("truncated"));
    assert!(pickle_err(b"\x80\x03X\xff\xff\xff\xffabc").contains("truncated"));
    assert!(pickle_err(b"\x80\x04\x95\x00\x00\x00\x00\x01\x00\x00\x00").contains("FRAME"));
    // non-UTF-8 text
    assert!(pickle_err(b"\x80\x03X\x02\x00\x00\x00\xff\xfe.").contains("not valid UTF-8"));
    assert!(pickle_err(b"\x80\x04\x8c\x02\xc3\x28.").contains("not valid UTF-8"));
    // stack and memo misuse, unknown opcodes, bad protocol, no STOP
    for (bad, needle) in [
        (&b"\x80\x02."[..], "empty stack"),
        (b"\x80\x02h\x07.", "never stored"),
        (b"\x80\x02t.", "without MARK"),
        (b"\x80\x02\xff.", "unknown opcode 0xff"),
        (b"\x80\x09N.", "unsupported protocol 9"),
        (b"\x80\x02N", "truncated"),
        (b"\x80\x02K\x01K\x02R.", "not an allowed global"),
        (b"\x80\x02}K\x01s.", "empty stack"),
        (b"\x80\x02K\x01K\x02K\x03u.", "without MARK"),
        (b"\x80\x02K\x01N\x81.", "not an allowed global"),
        (b"\x80\x02K\x01Q.", "persistent id"),
    ] {
        let err = pickle_err(bad);
        assert!(err.contains(needle), "{bad:?}: {err}");
    }
    // ndarray reconstruction with lying payload sizes
    let mut lie = b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R".to_vec();
    lie.extend_from_slice(b"(K\x01K\x64\x85cnumpy\ndtype\nX\x02\x00\x00\x00f8\x89\x88\x87R(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89C\x08\x00\x00\x00\x00\x00\x00\x00\x00tb.");
    let err = pickle::parse(&lie).unwrap_err().to_string();
    assert!(err.contains("needs 800 bytes of data, found 8"), "{err}");
}

/// Rewrites the uncompressed size of every central-directory entry.
fn patch_sizes(zip: &[u8], size: impl Fn(u32) -> u32) -> Vec<u8> {
    let mut out = zip.to_vec();
    let mut i = 0;
    while i + 46 <= out.len() {
        if out[i..i + 4] == *b"PK\x01\x02" {
            let current = u32::from_le_bytes(out[i + 24..i + 28].try_into().unwrap());
            out[i + 24..i + 28].copy_from_slice(&size(current).to_le_bytes());
            i += 46;
        } else {
            i += 1;
        }
    }
    out
}

#[test]
fn zip_members_with_wrong_sizes() {
    for file in ["npz/stored.npz", "npz/deflated.npz", "torch/torch_layout.pt"] {
        let good = bytes(file);
        // each lie is refused for what it is: a size the member cannot have, named with it
        for (label, change, says) in [
            ("bomb", Box::new(|_: u32| 0x7fff_ffffu32) as Box<dyn Fn(u32) -> u32>, "declares 2147483647 bytes from"),
            ("short", Box::new(|s| s - 1), "larger than its declared uncompressed size"),
            ("long", Box::new(|s| s + 1), "declares"),
        ] {
            let bad = patch_sizes(&good, change);
            let err = formats::read(&bad, &PickleOptions::default());
            let err = err.err().unwrap_or_else(|| panic!("{file} {label} accepted")).to_string();
            assert!(err.contains("member ") && err.contains(says), "{file} {label}: {err}");
        }
    }
    // A zip with no data.pkl is an npz; with a data.pkl but missing storage it fails cleanly.
    let err = torch::read(&bytes("npz/stored.npz")).unwrap_err().to_string();
    assert!(err.contains("no */data.pkl"), "{err}");
    assert!(npz::read(b"PK\x05\x06").is_err());
}

#[test]
fn file_errors_name_the_file() {
    let err = formats::load(&fixture("npy/does_not_exist.npy")).unwrap_err();
    assert!(matches!(err, Error::Io { .. }));
    assert!(err.to_string().contains("does_not_exist.npy"));
    let err = mesh::load(&fixture("expected.json")).unwrap_err().to_string();
    assert!(err.contains("expected.json") && err.contains("unknown mesh extension"), "{err}");
    assert!(mesh::read_obj(b"v 0 0 0\nv 1 0 0\nf 1 2 3\n").unwrap_err().to_string().contains("line 3"));
    assert!(mesh::read_obj(b"v 0 0 nan\n").is_err());
    assert!(mesh::read_ply(b"ply\nformat ascii 1.0\nelement vertex 99999999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n").unwrap_err().to_string().contains("more than the file can hold"));
    assert!(mesh::read_ply(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 1 2\n").unwrap_err().to_string().contains("uses vertex 1"));
}
