//! The shard loader on a prep of the embedded sample: batches identical whatever the worker
//! count, windows equal to the shard rows and zero-padded past a short sequence's end,
//! absent hands flagged, the epoch plan a pure function of its keys, and data that is not
//! the run's refused.

use crate::common;

use common::prepared;
use std::sync::Arc;
use train::data::{self, Batch, DataIdentity, Loader, LoaderOptions, PrepData, Values, WindowRef};

/// Stage 1's columns (the loader also reads `sequence_id` and `frame` to check each row).
const COLUMNS: [&str; 5] = ["bps", "angular_velocity", "contact", "nearest_vertex", "hand_present"];

fn columns() -> Vec<String> {
    COLUMNS.iter().map(|c| c.to_string()).collect()
}

fn epoch(data: &Arc<PrepData>, workers: usize, seed: u64) -> Vec<Batch> {
    let chosen = data.split("train").unwrap();
    let plan = data::epoch_plan(seed, 0, &chosen, |s| data.sequences[s].frames, 3, 120);
    let batches: Vec<Vec<WindowRef>> = plan.chunks(4).map(|c| c.to_vec()).collect();
    let options = LoaderOptions { length: 120, workers, prefetch: 3, cache_bytes: 4 << 20 };
    Loader::new(data.clone(), columns(), batches, &options).collect::<Result<Vec<_>, _>>().unwrap()
}

#[test]
fn batches_are_identical_for_one_two_and_four_workers() {
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let one = epoch(&data, 1, 7);
    assert_eq!(one.len(), (data.split("train").unwrap().len() * 3).div_ceil(4));
    assert!(one.iter().enumerate().all(|(i, b)| b.index == i));
    assert_eq!(epoch(&data, 2, 7), one);
    assert_eq!(epoch(&data, 4, 7), one);
    assert_ne!(epoch(&data, 1, 8), one, "another seed, another order");
}

#[test]
fn windows_hold_the_shard_rows_padded_and_masked() {
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    for batch in epoch(&data, 2, 3) {
        for w in batch.windows {
            let entry = &data.sequences[w.at.sequence];
            let valid = entry.frames.saturating_sub(w.at.start).min(120);
            assert!(w.at.start + 120 <= entry.frames.max(120), "{}: start {}", entry.id, w.at.start);
            assert_eq!(w.valid.iter().filter(|v| **v).count(), valid);
            assert!(w.valid[..valid].iter().all(|v| *v));
            // the same frames read straight from the shard
            let whole = data::decode_sequence(entry, &COLUMNS).unwrap();
            for name in &COLUMNS {
                let (width, got) = &w.columns[*name];
                let (_, all) = &whole.columns[*name];
                match (got, all) {
                    (Values::F32(g), Values::F32(a)) => {
                        assert_eq!(&g[..width * valid], &a[width * w.at.start..width * (w.at.start + valid)]);
                        assert!(g[width * valid..].iter().all(|v| *v == 0.0), "{name} padded with zeros");
                    }
                    (Values::U16(g), Values::U16(a)) => {
                        assert_eq!(&g[..width * valid], &a[width * w.at.start..width * (w.at.start + valid)]);
                        assert!(g[width * valid..].iter().all(|v| *v == 0));
                    }
                    (Values::Bool(g), Values::Bool(a)) => {
                        assert_eq!(&g[..width * valid], &a[width * w.at.start..width * (w.at.start + valid)]);
                        assert!(g[width * valid..].iter().all(|v| !*v));
                    }
                    _ => panic!("{name}: types differ"),
                }
            }
            // absent hands are flagged per frame (HOI4D: the left)
            let (_, Values::Bool(present)) = &w.columns["hand_present"] else { panic!("bool") };
            let hoi4d = entry.dataset == "hoi4d";
            for l in 0..valid {
                assert_eq!(present[2 * l..2 * l + 2], [!hoi4d, true], "{}", entry.id);
            }
        }
    }
    // short sequences get padded windows: the sample's GRAB clips are 50 and 60 frames
    assert!(data.sequences.iter().any(|s| s.frames < 120));
}

#[test]
fn the_epoch_plan_is_a_pure_function_of_its_keys() {
    let frames = |s: usize| [200, 50, 120, 121][s];
    let plan = |seed, epoch| data::epoch_plan(seed, epoch, &[0, 1, 2, 3], frames, 5, 120);
    assert_eq!(plan(1, 0), plan(1, 0));
    assert_ne!(plan(1, 0), plan(1, 1));
    assert_ne!(plan(1, 0), plan(2, 0));
    let p = plan(1, 0);
    assert_eq!(p.len(), 20);
    for s in 0..4 {
        let starts: Vec<usize> = p.iter().filter(|w| w.sequence == s).map(|w| w.start).collect();
        assert_eq!(starts.len(), 5);
        assert!(starts.iter().all(|&st| st <= frames(s).saturating_sub(120)), "{s}: {starts:?}");
    }
    assert!(p.iter().filter(|w| w.sequence == 0).any(|w| w.start > 0), "long sequences start anywhere");
    assert!(p.iter().filter(|w| w.sequence == 1 || w.sequence == 2).all(|w| w.start == 0));
}

#[test]
fn data_that_is_not_the_runs_is_refused() {
    let dir = prepared();
    let data = PrepData::open(&dir).unwrap();
    data.check_identity(&data.identity).unwrap();
    let other = DataIdentity { embedding_hash: "0".repeat(64), ..data.identity.clone() };
    let text = data.check_identity(&other).unwrap_err().to_string();
    assert!(text.contains("embedding hash") && text.contains("manifest.json"), "{text}");
    let other = DataIdentity { schema_version: "0.1.0".into(), ..data.identity.clone() };
    assert!(data.check_identity(&other).unwrap_err().to_string().contains("schema version"));
    let mut bases = data.identity.bps_basis.clone();
    bases.insert("arctic".into(), "x".into());
    let other = DataIdentity { bps_basis: bases, ..data.identity.clone() };
    assert!(data.check_identity(&other).unwrap_err().to_string().contains("BPS basis"));
    // not a prep output; a split with no sequences
    let text = PrepData::open(&dir.join("frames")).unwrap_err().to_string();
    assert!(text.contains("not a prep output"), "{text}");
    let text = data.split("val").unwrap_err().to_string();
    assert!(text.contains("no sequence in split \"val\""), "{text}");
}

#[test]
fn a_tiny_cache_gives_the_same_batches() {
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let chosen = data.split("train").unwrap();
    let plan = data::epoch_plan(7, 0, &chosen, |s| data.sequences[s].frames, 3, 120);
    let batches: Vec<Vec<WindowRef>> = plan.chunks(4).map(|c| c.to_vec()).collect();
    let run = |cache_bytes| {
        let options = LoaderOptions { length: 120, workers: 2, prefetch: 2, cache_bytes };
        Loader::new(data.clone(), columns(), batches.clone(), &options).collect::<Result<Vec<_>, _>>().unwrap()
    };
    assert_eq!(run(0), run(64 << 20));
}

#[test]
fn a_damaged_nearest_vertex_is_refused_with_its_sequence_and_frame() {
    use arrow_array::{Array, FixedSizeListArray, RecordBatch, UInt16Array};
    use parquet::arrow::ArrowWriter;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let data = PrepData::open(&prepared()).unwrap();
    let mut entry = data.sequences.iter().find(|s| s.id.starts_with("arctic/s01/box_use")).unwrap().clone();
    // a copy of its shard, row group for row group, with nearest_vertex of its frame 3,
    // point 7 set to 900 (the hand has 778 vertices)
    let damaged = std::env::temp_dir().join(format!("manidext-damaged-{}.parquet", std::process::id()));
    let groups = {
        let file = std::fs::File::open(&entry.shard).unwrap();
        ParquetRecordBatchReaderBuilder::try_new(file).unwrap().metadata().num_row_groups()
    };
    let mut writer: Option<ArrowWriter<std::fs::File>> = None;
    let mut row = 0usize;
    for g in 0..groups {
        let file = std::fs::File::open(&entry.shard).unwrap();
        let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().with_row_groups(vec![g]).build().unwrap();
        for batch in reader {
            let batch = batch.unwrap();
            let at = batch.schema().index_of("nearest_vertex").unwrap();
            let list = batch.column(at).as_any().downcast_ref::<FixedSizeListArray>().unwrap();
            let width = list.value_length() as usize;
            let mut values = list.values().as_any().downcast_ref::<UInt16Array>().unwrap().values().to_vec();
            let target = entry.first_row as usize + 3;
            if (row..row + batch.num_rows()).contains(&target) {
                values[(target - row) * width + 7] = 900;
            }
            row += batch.num_rows();
            let field = match batch.schema().field(at).data_type() {
                arrow_schema::DataType::FixedSizeList(f, _) => f.clone(),
                _ => unreachable!(),
            };
            let column = FixedSizeListArray::new(field, width as i32, Arc::new(UInt16Array::from(values)), None);
            let mut columns = batch.columns().to_vec();
            columns[at] = Arc::new(column);
            let batch = RecordBatch::try_new(batch.schema(), columns).unwrap();
            let w = writer.get_or_insert_with(|| {
                ArrowWriter::try_new(std::fs::File::create(&damaged).unwrap(), batch.schema(), None).unwrap()
            });
            w.write(&batch).unwrap();
        }
        writer.as_mut().unwrap().flush().unwrap(); // one row group per row group
    }
    writer.unwrap().close().unwrap();
    let original = entry.shard.clone();
    entry.shard = damaged.clone();
    let text = data::decode_sequence(&entry, &["nearest_vertex", "contact"]).err().unwrap().to_string();
    assert!(
        text.contains(&entry.id) && text.contains("frame 3") && text.contains("nearest_vertex[7] is 900"),
        "{text}"
    );
    // the copy itself is sound: the same columns without the damaged one decode
    assert!(data::decode_sequence(&entry, &["contact"]).is_ok());
    entry.shard = original;
    assert!(data::decode_sequence(&entry, &["nearest_vertex"]).is_ok());
    let _ = std::fs::remove_file(damaged);
}

#[test]
fn surface_points_are_area_weighted_and_follow_the_parts_as_they_move() {
    use pipeline::datasets::Articulation;
    use pipeline::stages::object::ObjectModel;
    use train::data::objects::Object;
    // two triangles of areas 1 : 3 in part 0 and a third in part 1, on a hinge along x
    let v = vec![
        [0.0, 0.0, 0.0],
        [0.1, 0.0, 0.0],
        [0.0, 0.1, 0.0],
        [0.2, 0.0, 0.0],
        [0.2, 0.3, 0.0],
        [0.5, 0.0, 0.0],
        [0.0, 0.2, 0.1],
        [0.1, 0.2, 0.1],
        [0.0, 0.3, 0.1],
    ];
    let faces = vec![[0, 1, 2], [3, 5, 4], [6, 7, 8]];
    let model = ObjectModel::new("hinged", v, faces, vec![0, 0, 0, 0, 0, 0, 1, 1, 1], Some([1.0, 0.0, 0.0]));
    let object = Object { model, articulation: Articulation::Revolute { axis: [1.0, 0.0, 0.0], pivot: [0.0; 3] } };
    let sample = object.surface_sample(20_000, 7);
    assert_eq!(object.surface_sample(20_000, 7), sample, "seeded");
    // areas 0.005, 0.045 and 0.005: shares 1/11, 9/11, 1/11
    let share = |f: [u32; 3]| sample.samples.iter().filter(|s| s.0 == f).count() as f64 / 20_000.0;
    for (f, want) in [([0, 1, 2], 1.0 / 11.0), ([3, 5, 4], 9.0 / 11.0), ([6, 7, 8], 1.0 / 11.0)] {
        assert!((share(f) - want).abs() < 0.01, "{f:?}: {} vs {want}", share(f));
    }
    // at 0.7 rad every point lies on the posed mesh (its own face posed)
    let posed = object.posed(0.7);
    for (p, (f, _)) in sample.posed(&posed).iter().zip(&sample.samples) {
        let d2 = train::eval::solid::point_triangle_distance2(p, f.map(|i| posed[i as usize]));
        assert!(d2 < 1e-18, "{p:?} off its face {f:?}");
    }
    assert_ne!(sample.posed(&posed), sample.posed(&object.posed(0.0)), "the part-1 points move");
}
