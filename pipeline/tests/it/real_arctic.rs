//! The real ARCTIC release in `../shared/data/arctic` (skipped when absent): discovery takes
//! every sequence ARCTIC ships there, its retakes among them, with the object ARCTIC's own
//! code reads from the name, and every object it names has a template.

use crate::common;

use pipeline::datasets::arctic::Arctic;
use std::collections::BTreeSet;

#[test]
fn every_real_sequence_is_discovered_with_an_object_that_has_a_template() {
    let Some(root) = common::real_data("arctic") else { return };
    let arctic = Arctic::new(&root, &["s09".into()]).unwrap();
    let sequences = arctic.discover().unwrap();
    let files = std::fs::read_dir(root.join("raw_seqs"))
        .unwrap()
        .flat_map(|s| std::fs::read_dir(s.unwrap().path()).unwrap())
        .filter(|f| f.as_ref().unwrap().file_name().to_string_lossy().ends_with(".mano.npy"))
        .count();
    assert_eq!(sequences.len(), files, "one sequence per .mano.npy");
    let templates: BTreeSet<String> = std::fs::read_dir(root.join("meta/object_vtemplates"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let mut retakes = 0;
    for s in &sequences {
        let info = &s.info;
        let stem = info.id.rsplit('/').next().unwrap();
        assert!(stem.starts_with(&format!("{}_{}_", info.object, info.action)), "{}", info.id);
        assert!(matches!(info.action.as_str(), "grab" | "use"), "{}: action {}", info.id, info.action);
        assert!(templates.contains(&info.object), "{}: no template for {}", info.id, info.object);
        assert!(s.object.is_file(), "{}: {} missing", info.id, s.object.display());
        assert_eq!(info.split == "test", info.subject == "s09", "{}", info.id);
        retakes += usize::from(stem.contains("_retake"));
    }
    assert_eq!(retakes, 7, "ARCTIC's seven retakes");
}
