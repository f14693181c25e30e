//! Location text: whether a location is an `s3://` one, command-line locations parsed
//! (`file://` URLs turned into local paths) and `s3://` URLs split into bucket and key.

use crate::formats::{Error, Result};
use std::path::{Path, PathBuf};

/// The URL scheme of object-store locations.
pub const S3: &str = "s3://";

/// True for an `s3://` location.
pub fn is_remote(path: &Path) -> bool {
    path.to_str().is_some_and(|s| s.starts_with(S3))
}

/// A command-line location: `file:///x` → `/x`, `s3://b/k` kept (without a trailing
/// `/`), anything else a local path. A malformed URL is an error naming it.
pub fn location(arg: &Path) -> Result<PathBuf> {
    let Some(text) = arg.to_str() else { return Ok(arg.to_owned()) };
    if let Some(rest) = text.strip_prefix("file://") {
        if !rest.starts_with('/') {
            return Err(bad_url(text, "a file:// URL needs an absolute path (file:///data/out)"));
        }
        return Ok(PathBuf::from(rest));
    }
    if text.starts_with(S3) {
        let url = text.trim_end_matches('/');
        split(url).map_err(|m| bad_url(text, &m))?;
        return Ok(PathBuf::from(url));
    }
    if let Some((scheme, _)) = text.split_once("://")
        && !scheme.is_empty()
        && scheme.chars().all(|c| c.is_ascii_alphanumeric() || c == '+')
    {
        return Err(bad_url(text, &format!("{scheme}:// is not supported (use a local path, file:// or s3://)")));
    }
    Ok(arg.to_owned())
}

pub(super) fn bad_url(text: &str, message: &str) -> Error {
    Error::Io { path: PathBuf::from(text), error: std::io::Error::new(std::io::ErrorKind::InvalidInput, message) }
}

/// `s3://bucket/key/parts` → ("bucket", "key/parts").
pub(super) fn split(url: &str) -> std::result::Result<(&str, &str), String> {
    let rest = url.strip_prefix(S3).ok_or_else(|| "not an s3:// URL".to_owned())?;
    let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err("no bucket in the URL (s3://bucket/prefix)".into());
    }
    if key.split('/').any(|p| p == "." || p == "..") || key.contains("//") {
        return Err("the key has an empty, `.` or `..` segment".into());
    }
    Ok((bucket, key))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse_and_bad_urls_are_named() {
        assert_eq!(location(Path::new("file:///tmp/x")).unwrap(), PathBuf::from("/tmp/x"));
        assert_eq!(location(Path::new("s3://b/p/q/")).unwrap(), PathBuf::from("s3://b/p/q"));
        assert_eq!(location(Path::new("out/sample")).unwrap(), PathBuf::from("out/sample"));
        assert!(is_remote(Path::new("s3://b")));
        assert!(!is_remote(Path::new("/s3://b")));
        for bad in ["file://relative", "s3:///key", "s3://b/a//c", "s3://b/../c", "gs://b/x"] {
            let e = location(Path::new(bad)).unwrap_err().to_string();
            assert!(e.starts_with(bad), "{e}");
        }
        assert_eq!(split("s3://bucket").unwrap(), ("bucket", ""));
        assert_eq!(split("s3://bucket/a/b").unwrap(), ("bucket", "a/b"));
    }

    #[test]
    fn joined_paths_keep_the_url() {
        let p = Path::new("s3://bucket/prefix").join("frames/dataset=grab/x.parquet");
        assert_eq!(p.to_str().unwrap(), "s3://bucket/prefix/frames/dataset=grab/x.parquet");
        assert!(is_remote(&p));
        assert_eq!(p.parent().unwrap().to_str().unwrap(), "s3://bucket/prefix/frames/dataset=grab");
    }
}
