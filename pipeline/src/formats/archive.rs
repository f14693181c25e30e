//! Zip archives (`.npz`, `torch.save` files) read with sizes checked against the file.

use super::error::{Error, Result};
use std::io::{Cursor, Read};

/// Deflate cannot compress better than about 1032:1; a member claiming more is lying.
const MAX_DEFLATE_RATIO: u64 = 1100;

/// An archive held in memory.
pub struct Archive<'a> {
    zip: zip::ZipArchive<Cursor<&'a [u8]>>,
    format: &'static str,
    file_len: u64,
}

impl<'a> Archive<'a> {
    pub fn new(bytes: &'a [u8], format: &'static str) -> Result<Self> {
        let zip = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| Error::malformed(format, format!("not a readable zip archive ({e})")))?;
        Ok(Archive { zip, format, file_len: bytes.len() as u64 })
    }

    /// Member names in the order of the central directory.
    pub fn names_in_order(&mut self) -> Result<Vec<String>> {
        (0..self.zip.len())
            .map(|i| {
                let file =
                    self.zip.by_index_raw(i).map_err(|e| Error::malformed(self.format, format!("member {i}: {e}")))?;
                let name =
                    file.name().map_err(|e| Error::malformed(self.format, format!("member {i}: bad name ({e})")))?;
                Ok(name.into_owned())
            })
            .collect()
    }

    /// Reads one member whole, refusing sizes the archive cannot justify.
    pub fn read(&mut self, name: &str) -> Result<Vec<u8>> {
        let format = self.format;
        let file_len = self.file_len;
        let bad = |m: String| Error::malformed(format, format!("member {name}: {m}"));
        let mut file = self.zip.by_name(name).map_err(|e| bad(e.to_string()))?;
        let size = file.size();
        let compressed = file.compressed_size();
        if compressed > file_len {
            return Err(bad(format!("compressed size {compressed} exceeds the archive size {file_len}")));
        }
        let stored = file.compression() == zip::CompressionMethod::Stored;
        let plausible =
            if stored { compressed } else { compressed.saturating_mul(MAX_DEFLATE_RATIO).saturating_add(1024) };
        if size > plausible {
            return Err(bad(format!("declares {size} bytes from {compressed} compressed bytes")));
        }
        let size = usize::try_from(size).map_err(|_| bad("too large for memory".into()))?;
        let mut out = Vec::with_capacity(size);
        (&mut file).take(size as u64 + 1).read_to_end(&mut out).map_err(|e| bad(format!("cannot be read ({e})")))?;
        if out.len() != size {
            return Err(bad(format!("declares {size} bytes, holds {}", out.len())));
        }
        Ok(out)
    }
}
