//! `manidext view`: one sequence (and a generated sample) as MCAP, or a frame as PNG.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args)]
pub(crate) struct ViewArgs {
    /// The sequence id (sequences.parquet), or a trajectory sequence of --generated.
    #[arg(long)]
    sequence: String,
    /// The prep output (default: the one --generated names, else the embedded sample's).
    #[arg(long)]
    data: Option<PathBuf>,
    /// A generated folder (`manidext sample --out`) made from the same data: its hands
    /// are shown beside the data's.
    #[arg(long)]
    generated: Option<PathBuf>,
    /// The generated sample to show (default: the first).
    #[arg(long, requires = "generated")]
    sample: Option<u32>,
    /// The MCAP file (default: out/view/<sequence>.mcap).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Clip frames A..B (B exclusive), A.. or one frame N.
    #[arg(long, value_parser = train::view::parse_frames)]
    frames: Option<(usize, Option<usize>)>,
    /// Root the scene in the world (default): /tf holds world → object.
    #[arg(long, conflicts_with = "object_frame")]
    world: bool,
    /// Root the scene in the object's canonical frame: /tf holds object → world.
    #[arg(long)]
    object_frame: bool,
    /// Also (or, without --out, only) draw one frame as a PNG still.
    #[arg(long)]
    png: Option<PathBuf>,
    /// The still's clip frame (default: the frame where the hands touch the object most).
    #[arg(long, requires = "png")]
    frame: Option<usize>,
    /// The still's up axis in the display frame: x, y, z, -x, -y or -z.
    #[arg(long, default_value = "z", value_parser = train::view::render::parse_up, requires = "png")]
    up: [f64; 3],
    /// The still's size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "960x720", value_parser = parse_size, requires = "png")]
    size: (u32, u32),
    /// The MANO folder (default: the one the data names).
    #[arg(long)]
    hand_model: Option<PathBuf>,
}

fn parse_size(text: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = text.split_once('x').ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT"))?;
    let n = |s: &str| s.parse::<u32>().map_err(|_| format!("{s:?} is not a pixel count"));
    Ok((n(w)?, n(h)?))
}

pub(crate) fn run(args: ViewArgs) -> Result<ExitCode> {
    use train::view::{Frame, ViewOptions, default_output, load_scene, write_mcap};
    // a generated folder in a bucket: read from a local copy
    let generated = match &args.generated {
        Some(g) => Some(super::Output::open(g, false, &[])?.local),
        None => None,
    };
    let data_dir = match (&args.data, &generated) {
        (Some(d), _) => d.clone(),
        (None, Some(g)) => train::sample::generated::GeneratedManifest::read(g)?.data.dir,
        (None, None) => PathBuf::from("out/sample"),
    };
    let data = train::data::PrepData::open(&super::location(&data_dir)?)?;
    let options = ViewOptions {
        sequence: args.sequence.clone(),
        generated: generated.clone(),
        sample: args.sample,
        frames: args.frames,
        hand_model: args.hand_model.clone(),
    };
    let started = Instant::now();
    let scene = load_scene(&data, &options)?;
    let loaded = started.elapsed().as_secs_f64();
    let frame_mode = if args.object_frame { Frame::Object } else { Frame::World };
    let what = match &scene.generated {
        Some((sample, seed, _)) => format!(" with generated sample {sample} (seed {seed})"),
        None => String::new(),
    };
    eprintln!(
        "view: {} frames {}..{} of {}{what}, posed in {loaded:.1} s",
        scene.frames,
        scene.first,
        scene.first + scene.frames,
        scene.id
    );
    if let Some(png) = &args.png {
        let frame = match args.frame {
            Some(f) if f < scene.first || f >= scene.first + scene.frames => {
                anyhow::bail!("--frame {f}: the view has clip frames {}..{}", scene.first, scene.first + scene.frames)
            }
            f => f.map(|f| f - scene.first),
        };
        let still = train::view::render::StillOptions {
            frame,
            width: args.size.0,
            height: args.size.1,
            up: args.up,
            frame_mode,
        };
        let (bytes, f) = train::view::render::still(&scene, &still)?;
        pipeline::store::write_atomic(png, &bytes)?;
        outln!("view: frame {} drawn to {} ({} bytes)", scene.first + f, png.display(), bytes.len());
    }
    if args.png.is_none() || args.out.is_some() {
        let out = args.out.clone().unwrap_or_else(|| default_output(&scene.id, "mcap"));
        let started = Instant::now();
        let stats = write_mcap(&scene, frame_mode, &out)?;
        let seconds = started.elapsed().as_secs_f64();
        outln!(
            "view: {} messages, {} frames into {} ({} bytes, {:.0} bytes/frame; {:.1} frames/s written)",
            stats.messages,
            stats.frames,
            out.display(),
            stats.bytes,
            stats.bytes as f64 / stats.frames.max(1) as f64,
            stats.frames as f64 / seconds.max(1e-9)
        );
    }
    Ok(ExitCode::SUCCESS)
}
