//! `docs/tables.md` lists every column of every table as the schemas define it.

const START: &str = "<!-- columns:";
const END: &str = "<!-- end of columns -->";

#[test]
fn the_table_reference_matches_the_schemas() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/tables.md");
    let rendered = schemas::tables::markdown();
    let body = |text: &str| -> (usize, usize) {
        let start = text.find(START).expect("columns marker");
        let body_start = start + text[start..].find("-->").expect("end of the marker comment") + 4;
        (body_start, text.find(END).expect("end marker"))
    };
    let mut text = std::fs::read_to_string(&path).unwrap();
    if std::env::var_os("MANIDEXT_WRITE_DOCS").is_some() {
        // rewrite the reference, then check what was written like any other run
        let (body_start, end) = body(&text);
        let new = format!("{}\n{rendered}{}", &text[..body_start - 1], &text[end..]);
        std::fs::write(&path, new).unwrap();
        text = std::fs::read_to_string(&path).unwrap();
    }
    let (body_start, end) = body(&text);
    assert_eq!(
        text[body_start..end].trim(),
        rendered.trim(),
        "docs/tables.md is out of date: MANIDEXT_WRITE_DOCS=1 cargo test --release -p schemas"
    );
    // every column of every table appears in the committed file, in its table's section
    // (between its `### table` heading and the next one), in the schema's order
    let doc = &text[body_start..end];
    for (table, schema) in schemas::tables::all() {
        let heading = format!("### `{table}`");
        let from = doc.find(&heading).unwrap_or_else(|| panic!("no section for {table}")) + heading.len();
        let section = &doc[from..doc[from..].find("### `").map_or(doc.len(), |n| from + n)];
        let mut at = 0;
        for field in schema.fields() {
            let row = format!("| `{}` |", field.name());
            let found =
                section[at..].find(&row).unwrap_or_else(|| panic!("{table}.{} not in its section", field.name()));
            at += found + row.len();
        }
    }
}
