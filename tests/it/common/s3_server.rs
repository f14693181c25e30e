//! An S3-compatible server for tests and benchmarks: `s3s-fs` (an S3 server on a folder,
//! from crates.io) on 127.0.0.1, with SigV4 authentication, on a Tokio runtime of its
//! own; the bucket's objects are the files below `root/<bucket>`. Included by
//! `tests/it/object_store.rs` and `benches/store.rs` (`#[path]`).
#![allow(dead_code)]

use hyper_util::rt::{TokioExecutor, TokioIo};
use hyper_util::server::conn::auto::Builder as ConnBuilder;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

pub const BUCKET: &str = "data";
pub const KEY: &str = "manidext-test-key";
pub const SECRET: &str = "manidext-test-secret";

/// An S3 server on `root` (bucket `data`), on its own Tokio runtime; stopped when dropped.
pub struct Server {
    runtime: Option<tokio::runtime::Runtime>,
    pub addr: SocketAddr,
    root: PathBuf,
}

impl Server {
    pub fn start(root: &Path) -> Server {
        std::fs::create_dir_all(root.join(BUCKET)).unwrap();
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let addr = listener.local_addr().unwrap();
        let mut builder = s3s::service::S3ServiceBuilder::new(s3s_fs::FileSystem::new(root).unwrap());
        builder.set_auth(s3s::auth::SimpleAuth::from_single(KEY, SECRET));
        let service = builder.build();
        runtime.spawn(async move {
            loop {
                let Ok((socket, _)) = listener.accept().await else { continue };
                let builder = ConnBuilder::new(TokioExecutor::new());
                let connection = builder.serve_connection(TokioIo::new(socket), service.clone()).into_owned();
                tokio::spawn(async move {
                    let _ = connection.await;
                });
            }
        });
        Server { runtime: Some(runtime), addr, root: root.to_owned() }
    }

    /// Stops accepting and drops every open connection.
    pub fn stop(&mut self) {
        if let Some(r) = self.runtime.take() {
            r.shutdown_background();
        }
    }

    /// The folder that holds the objects under `prefix`.
    pub fn objects(&self, prefix: &str) -> PathBuf {
        self.root.join(BUCKET).join(prefix)
    }

    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{BUCKET}/{prefix}")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop();
    }
}
