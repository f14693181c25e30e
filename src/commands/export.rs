//! `manidext export`: a generated folder's hands as MANO parameters (npz) or meshes (ply, glb).

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub(crate) struct ExportArgs {
    /// The generated folder (`manidext sample --out`).
    #[arg(long, default_value = "out/generated")]
    generated: PathBuf,
    /// The prep output (default: the one the generated folder names).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Sequences to export (default: all of the folder's).
    #[arg(long, num_args = 1..)]
    sequence: Vec<String>,
    /// npz (MANO parameters for smplx), ply (a mesh a frame) or gltf (one animated .glb).
    #[arg(long, value_parser = clap::value_parser!(train::export::Format))]
    format: train::export::Format,
    /// The folder the files go into.
    #[arg(long, default_value = "out/export")]
    out: PathBuf,
    /// The MANO folder (default: the one the data names).
    #[arg(long)]
    hand_model: Option<PathBuf>,
}

pub(crate) fn run(args: ExportArgs) -> Result<ExitCode> {
    let generated = super::Output::open(&args.generated, false, &[])?.local;
    let manifest = train::sample::generated::GeneratedManifest::read(&generated)?;
    let data_dir = match &args.data {
        Some(d) => super::location(d)?,
        None => manifest.data.dir.clone(),
    };
    let data = train::data::PrepData::open(&data_dir)?;
    let clock = std::time::Instant::now();
    let (mut files, mut bytes) = (0usize, 0u64);
    let options = train::export::ExportOptions {
        sequences: args.sequence.clone(),
        format: args.format,
        hand_model: args.hand_model.clone(),
    };
    let written = train::export::export(&generated, &data, &options, &args.out, &mut |event| {
        let train::export::ExportProgress::Written { sequence, sample, path, bytes: b } = event;
        files += 1;
        bytes += b;
        if args.format != train::export::Format::Ply || files.is_multiple_of(100) {
            eprintln!("export: {sequence} sample {sample}: {} ({:.1} MB)", path.display(), b as f64 / 1e6);
        }
    })?;
    outln!(
        "export: {} file(s), {:.1} MB, into {} in {:.1} s",
        written.len(),
        bytes as f64 / 1e6,
        args.out.display(),
        clock.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
