//! `docs/tables.md` lists every column of every table as the schemas define it.

const START: &str = "<!-- columns:";
const END: &str = "<!-- end of columns -->";

#[test]
fn the_table_reference_matches_the_schemas() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/tables.md");
    let text = std::fs::read_to_string(&path).unwrap();
    let start = text.find(START).expect("columns marker");
    let body_start = start + text[start..].find("-->").expect("end of the marker comment") + 4;
    let end = text.find(END).expect("end marker");
    let rendered = schemas::tables::markdown();
    if std::env::var_os("MANIDEXT_WRITE_DOCS").is_some() {
        let new = format!("{}\n{rendered}{}", &text[..body_start - 1], &text[end..]);
        std::fs::write(&path, new).unwrap();
        return;
    }
    assert_eq!(
        text[body_start..end].trim(),
        rendered.trim(),
        "docs/tables.md is out of date: MANIDEXT_WRITE_DOCS=1 cargo test --release -p schemas"
    );
    // every column of every table appears, under its table
    for (table, schema) in schemas::tables::all() {
        for field in schema.fields() {
            assert!(rendered.contains(&format!("| `{}` |", field.name())), "{table}.{}", field.name());
        }
    }
}
