//! Lowercase hex of bytes (digests in manifests, metadata and object keys), kept apart
//! so that `store` and `embed` both use it without importing each other.

pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
