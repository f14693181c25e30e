//! Decoding one sequence's rows of its shard: only the projected columns, only its row
//! group's rows, into typed [`Values`] per column.

use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use schemas::tables::frames;
use std::collections::BTreeMap;

use arrow_array::{Array, BooleanArray, FixedSizeListArray, Float32Array, StringArray, UInt16Array, UInt32Array};

use super::{DataError, Result, SequenceEntry, bad, typed};

/// A column as it is decoded: `width` values per frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    U16(Vec<u16>),
    Bool(Vec<bool>),
}

impl Values {
    pub fn len(&self) -> usize {
        match self {
            Values::F32(v) => v.len(),
            Values::U16(v) => v.len(),
            Values::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub(super) fn bytes(&self) -> usize {
        match self {
            Values::F32(v) => 4 * v.len(),
            Values::U16(v) => 2 * v.len(),
            Values::Bool(v) => v.len(),
        }
    }

    /// Frames `start..start + valid` of a column of `width`, zero past the end, `length` frames.
    pub fn window(&self, width: usize, start: usize, valid: usize, length: usize) -> Values {
        fn cut<T: Copy + Default>(v: &[T], width: usize, start: usize, valid: usize, length: usize) -> Vec<T> {
            let mut out = vec![T::default(); width * length];
            out[..width * valid].copy_from_slice(&v[width * start..width * (start + valid)]);
            out
        }
        match self {
            Values::F32(v) => Values::F32(cut(v, width, start, valid, length)),
            Values::U16(v) => Values::U16(cut(v, width, start, valid, length)),
            Values::Bool(v) => Values::Bool(cut(v, width, start, valid, length)),
        }
    }
}

/// Decoded columns by name: (values per frame, values).
pub type Columns = BTreeMap<String, (usize, Values)>;

/// The decoded columns of one whole sequence.
#[derive(Debug)]
pub struct Decoded {
    pub frames: usize,
    /// name → (width, values)
    pub columns: BTreeMap<String, (usize, Values)>,
}

impl Decoded {
    pub(super) fn bytes(&self) -> usize {
        self.columns.values().map(|(_, v)| v.bytes()).sum()
    }
}

/// Reads the projected `columns` of one sequence's rows: from a local shard through the
/// file, from an object store by range requests (the footer, then the projected column
/// chunks of the sequence's row group, coalesced).
pub fn decode_sequence(entry: &SequenceEntry, columns: &[&str]) -> Result<Decoded> {
    let path = &entry.shard;
    if pipeline::store::is_remote(path) {
        let (remote, metadata) = remote_shard(path)?;
        if let Some(group) = metadata.metadata().row_groups().get(entry.row_group) {
            let names = wanted_columns(columns);
            let ranges: Vec<std::ops::Range<u64>> = group
                .columns()
                .iter()
                .filter(|c| names.contains(&c.column_path().parts()[0].as_str()))
                .map(|c| {
                    let (start, length) = c.byte_range();
                    start..start + length
                })
                .collect();
            remote.prefetch(&ranges).map_err(super::store_error(path))?;
        }
        return decode_from(ParquetRecordBatchReaderBuilder::new_with_metadata(remote, metadata), entry, columns);
    }
    let file = std::fs::File::open(path).map_err(|source| DataError::Io { path: path.clone(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(path, e.to_string()))?;
    decode_from(builder, entry, columns)
}

/// A shard in an object store and its metadata: the footer is read once per shard and
/// process (a HEAD and one tail request), after which a sequence's columns cost one
/// coalesced range request.
fn remote_shard(
    path: &std::path::Path,
) -> Result<(pipeline::store::RemoteFile, parquet::arrow::arrow_reader::ArrowReaderMetadata)> {
    use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions};
    use std::sync::{Mutex, OnceLock};
    type Footers = Mutex<std::collections::HashMap<std::path::PathBuf, (u64, ArrowReaderMetadata)>>;
    static FOOTERS: OnceLock<Footers> = OnceLock::new();
    let footers = FOOTERS.get_or_init(Default::default);
    let known = footers.lock().unwrap_or_else(|p| p.into_inner()).get(path).cloned();
    if let Some((len, metadata)) = known {
        return Ok((pipeline::store::RemoteFile::with_len(path, len).map_err(super::store_error(path))?, metadata));
    }
    let remote = pipeline::store::RemoteFile::open(path).map_err(super::store_error(path))?;
    let metadata =
        ArrowReaderMetadata::load(&remote, ArrowReaderOptions::default()).map_err(|e| bad(path, e.to_string()))?;
    use parquet::file::reader::Length;
    footers.lock().unwrap_or_else(|p| p.into_inner()).insert(path.to_owned(), (remote.len(), metadata.clone()));
    Ok((remote, metadata))
}

/// The columns read for `columns`: the sequence id and frame (checked) first.
fn wanted_columns<'a>(columns: &[&'a str]) -> Vec<&'a str> {
    let mut wanted: Vec<&str> = vec![frames::SEQUENCE_ID, frames::FRAME];
    wanted.extend(columns.iter().copied().filter(|c| *c != frames::SEQUENCE_ID && *c != frames::FRAME));
    wanted
}

fn decode_from<R: parquet::file::reader::ChunkReader + 'static>(
    builder: ParquetRecordBatchReaderBuilder<R>,
    entry: &SequenceEntry,
    columns: &[&str],
) -> Result<Decoded> {
    let path = &entry.shard;
    let metadata = builder.metadata().clone();
    if entry.row_group >= metadata.num_row_groups() {
        return Err(bad(path, format!("{}: row group {} of {}", entry.id, entry.row_group, metadata.num_row_groups())));
    }
    let before: u64 = (0..entry.row_group).map(|g| metadata.row_group(g).num_rows() as u64).sum();
    let in_group = metadata.row_group(entry.row_group).num_rows() as u64;
    let offset =
        entry.first_row.checked_sub(before).filter(|o| o + entry.frames as u64 <= in_group).ok_or_else(|| {
            bad(path, format!("{}: rows {}.. do not lie in row group {}", entry.id, entry.first_row, entry.row_group))
        })?;
    let schema = builder.schema().clone();
    let wanted = wanted_columns(columns);
    let mut roots = Vec::new();
    for name in &wanted {
        roots.push(schema.index_of(name).map_err(|_| bad(path, format!("no column {name}")))?);
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let selection = RowSelection::from(vec![RowSelector::skip(offset as usize), RowSelector::select(entry.frames)]);
    let reader = builder
        .with_row_groups(vec![entry.row_group])
        .with_projection(mask)
        .with_row_selection(selection)
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    let mut out: BTreeMap<String, (usize, Values)> = BTreeMap::new();
    let mut rows = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, e.to_string()))?;
        let ids = typed::<StringArray>(&batch, frames::SEQUENCE_ID, path)?;
        let frame = typed::<UInt32Array>(&batch, frames::FRAME, path)?;
        for r in 0..batch.num_rows() {
            if ids.value(r) != entry.id || frame.value(r) as usize != rows + r {
                return Err(bad(
                    path,
                    format!("{}: row {} holds {} frame {}", entry.id, rows + r, ids.value(r), frame.value(r)),
                ));
            }
        }
        rows += batch.num_rows();
        for name in columns {
            let column = batch.column_by_name(name).ok_or_else(|| bad(path, format!("no column {name}")))?;
            // fixed-size lists: `width` items per frame; scalar columns: one
            let (width, items) = match column.as_any().downcast_ref::<FixedSizeListArray>() {
                Some(list) => {
                    let width = list.value_length() as usize;
                    (width, list.values().slice(list.offset() * width, list.len() * width))
                }
                None => (1, column.clone()),
            };
            let slot = out.entry((*name).to_owned()).or_insert_with(|| {
                let empty = if items.as_any().is::<UInt16Array>() {
                    Values::U16(Vec::new())
                } else if items.as_any().is::<BooleanArray>() {
                    Values::Bool(Vec::new())
                } else {
                    Values::F32(Vec::new())
                };
                (width, empty)
            });
            match (&mut slot.1, items.as_any()) {
                (Values::F32(v), a) if a.is::<Float32Array>() => {
                    v.extend_from_slice(a.downcast_ref::<Float32Array>().expect("checked").values())
                }
                (Values::U16(v), a) if a.is::<UInt16Array>() => {
                    v.extend_from_slice(a.downcast_ref::<UInt16Array>().expect("checked").values())
                }
                (Values::Bool(v), a) if a.is::<BooleanArray>() => {
                    let b = a.downcast_ref::<BooleanArray>().expect("checked");
                    v.extend((0..b.len()).map(|i| b.value(i)));
                }
                _ => return Err(bad(path, format!("{name}: items are not f32, u16 or bool"))),
            }
        }
    }
    if rows != entry.frames {
        return Err(bad(path, format!("{}: {rows} rows read, {} expected", entry.id, entry.frames)));
    }
    for (name, (width, values)) in &out {
        debug_assert_eq!(values.len(), width * rows, "{name}");
    }
    // indices into the hand's vertices and the object's points: in range, or 65535 (an
    // absent hand); a damaged shard is refused here rather than clamped by its readers
    for (name, limit) in
        [(frames::NEAREST_VERTEX, schemas::HAND_VERTICES), (frames::CORRESPONDENCE, schemas::BPS_POINTS)]
    {
        if let Some((width, Values::U16(v))) = out.get(name)
            && let Some(k) = v.iter().position(|&x| x != u16::MAX && usize::from(x) >= limit)
        {
            return Err(bad(
                path,
                format!(
                    "{}: frame {}: {name}[{}] is {}, past the {limit} it indexes (65535 marks an absent hand)",
                    entry.id,
                    k / width,
                    k % width,
                    v[k]
                ),
            ));
        }
    }
    Ok(Decoded { frames: rows, columns: out })
}
