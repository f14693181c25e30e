//! `manidext`: the command line. `main` parses the arguments and dispatches; each
//! subcommand's flags and glue are in `commands/` (one file each). Its one test checks that
//! docs/cli.md names every subcommand and flag clap defines.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// `print!` to stdout that ends the process quietly when the reader has gone away
/// (`manidext stats | head`), instead of panicking on the broken pipe.
fn write_stdout(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|_| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to stdout: {e}");
        std::process::exit(1);
    }
}

macro_rules! out {
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*)) };
}

macro_rules! outln {
    () => { $crate::write_stdout(format_args!("\n")) };
    ($($t:tt)*) => { $crate::write_stdout(format_args!("{}\n", format_args!($($t)*))) };
}

mod commands;

use commands::train::TrainStage;

#[derive(Parser)]
#[command(
    name = "manidext",
    version,
    about = "Hand-object interaction captures to sharded Parquet, and ManiDext training"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Raw sequences (ARCTIC, GRAB, HOI4D/CAMS) → sharded Parquet.
    Prep(commands::prep::PrepArgs),
    /// The parts of a sharded prep (`prep --shard I/N`, N outputs) → one prep output.
    Merge(commands::merge::MergeArgs),
    /// Geodesic correspondence embedding of the hand template → hand_embedding.parquet.
    Embed(commands::embed::EmbedArgs),
    /// SQL over a prepared dataset: tables frames, sequences, objects, hand_embedding,
    /// bps_basis, skipped; list functions list_max, list_min, list_mean, list_sum,
    /// count_above, list_argmin, list_argmax, list_at, half (see docs/cli.md).
    #[cfg(feature = "sql")]
    Sql(commands::sql::SqlArgs),
    /// Dataset statistics report, built from SQL queries (--show-sql prints them).
    #[cfg(feature = "sql")]
    Stats(commands::stats::StatsArgs),
    /// Train a diffusion stage from a prep output (stage1: maps; stage2: hands).
    Train {
        #[command(subcommand)]
        stage: TrainStage,
    },
    /// Two-stage inference: maps (stage 1), then hands (stage 2), for the data's sequences
    /// or a trajectory file, into a generated folder (table `generated` for `sql`).
    Sample(commands::sample::SampleArgs),
    /// The paper's metrics (Pen, V-Contact, V-MPVPE, penetration rate) of a generated
    /// folder beside the data's own hands; eval.parquet and a table like the paper's Tab. 2.
    Eval(commands::eval::EvalArgs),
    /// One sequence (and a generated sample of it) as an MCAP file for Foxglove and Rerun,
    /// or one frame of it as a PNG.
    View(commands::view::ViewArgs),
    /// A generated folder's hands for other tools: MANO parameters for smplx (npz), one mesh
    /// a frame (ply) or one animated glTF binary (gltf), in the trajectory's world frame.
    Export(commands::export::ExportArgs),
    /// Print the structure of an .npy, .npz, pickle, torch or mesh file; nothing is executed.
    Inspect(commands::inspect::InspectArgs),
    /// A prep output against its raw files: the stored hands posed from the output beside
    /// the raw hands the reader poses, and the ground truth's own Pen, V-Contact and
    /// penetration rate.
    Verify(commands::verify::VerifyArgs),
}

fn run(cli: Cli) -> Result<ExitCode> {
    if matches!(cli.command, Command::Train { .. } | Command::Sample(_) | Command::Eval(_) | Command::Verify(_)) {
        // tensors of hundreds of MB, freed and allocated again every step
        train::run::keep_freed_memory();
    }
    match cli.command {
        Command::Inspect(args) => commands::inspect::run(args),
        Command::Prep(args) => commands::prep::run(args),
        Command::Embed(args) => commands::embed::run(args),
        Command::Merge(args) => commands::merge::run(args),
        #[cfg(feature = "sql")]
        Command::Sql(args) => commands::sql::run(args),
        #[cfg(feature = "sql")]
        Command::Stats(args) => commands::stats::run(args),
        Command::Train { stage: TrainStage::Stage1(args) } => commands::train::run(1, args),
        Command::Train { stage: TrainStage::Stage2(args) } => commands::train::run(2, args),
        Command::Train { stage: TrainStage::Metrics(args) } => commands::train::metrics(args),
        Command::Sample(args) => commands::sample::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::View(args) => commands::view::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Verify(args) => commands::verify::run(args),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    //! docs/cli.md is the CLI's reference: each subcommand clap defines has its section there,
    //! headed `## manidext <path>`, and the section names each of its flags.

    use super::Cli;
    use clap::CommandFactory;

    const CLI_MD: &str = include_str!("../docs/cli.md");

    /// The text of the section headed exactly `## manidext <path>`, up to the next `## `
    /// heading (lines inside code fences are no headings); `None` without that heading.
    fn section(doc: &str, path: &str) -> Option<String> {
        let heading = format!("## manidext {path}");
        let mut fenced = false;
        let mut text: Option<String> = None;
        for line in doc.lines() {
            if line.trim_start().starts_with("```") {
                fenced = !fenced;
            } else if !fenced && line.starts_with("## ") {
                if text.is_some() {
                    break;
                }
                if line.trim_end() == heading {
                    text = Some(String::new());
                    continue;
                }
            }
            if let Some(text) = &mut text {
                text.push_str(line);
                text.push('\n');
            }
        }
        text
    }

    /// Whether `text` names `word` on its own, not inside a longer name: `--frame` is not
    /// found in `--frames`, nor `--hand-model` in `--hand-model-fix`.
    fn mentions(text: &str, word: &str) -> bool {
        let part = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        text.match_indices(word).any(|(i, _)| {
            let before = text[..i].chars().next_back();
            let after = text[i + word.len()..].chars().next();
            !before.is_some_and(part) && !after.is_some_and(part)
        })
    }

    /// Every subcommand below `command` with its path (`train stage1`), depth first; clap's
    /// generated `help` subcommand left out.
    fn subcommands<'c>(command: &'c clap::Command, prefix: &str, found: &mut Vec<(String, &'c clap::Command)>) {
        for sub in command.get_subcommands().filter(|s| s.get_name() != "help") {
            let name = sub.get_name();
            let path = if prefix.is_empty() { name.to_owned() } else { format!("{prefix} {name}") };
            found.push((path.clone(), sub));
            subcommands(sub, &path, found);
        }
    }

    /// The names by which docs/cli.md may name an argument, any one of which will do: `--long`
    /// for a flag (`-s` for one with a short name only), the value name or the id for a
    /// positional argument; `None` for clap's own `--help` and `--version`.
    fn names(arg: &clap::Arg) -> Option<Vec<String>> {
        let id = arg.get_id().as_str();
        if matches!(id, "help" | "version") || matches!(arg.get_long(), Some("help" | "version")) {
            return None;
        }
        if arg.is_positional() {
            let values = arg.get_value_names().unwrap_or_default();
            let mut names: Vec<String> = values.iter().map(|n| n.to_string()).collect();
            names.push(id.to_owned());
            return Some(names);
        }
        match (arg.get_long(), arg.get_short()) {
            (Some(long), _) => Some(vec![format!("--{long}")]),
            (None, Some(short)) => Some(vec![format!("-{short}")]),
            (None, None) => Some(vec![id.to_owned()]),
        }
    }

    #[test]
    fn docs_cli_md_names_every_subcommand_and_flag() {
        let cli = Cli::command();
        let mut found = Vec::new();
        subcommands(&cli, "", &mut found);
        let paths: Vec<&str> = found.iter().map(|(p, _)| p.as_str()).collect();
        for expected in ["prep", "merge", "train", "train stage1", "train stage2", "train metrics", "view"] {
            assert!(paths.contains(&expected), "the walk over the CLI missed `{expected}`: found {paths:?}");
        }
        let mut no_section = Vec::new();
        let mut unnamed = Vec::new();
        for (path, command) in &found {
            let Some(text) = section(CLI_MD, path) else {
                no_section.push(format!("`## manidext {path}`"));
                continue;
            };
            let missing: Vec<String> = command
                .get_arguments()
                .filter_map(names)
                .filter(|alternatives| !alternatives.iter().any(|n| mentions(&text, n)))
                .map(|alternatives| alternatives[0].clone())
                .collect();
            if !missing.is_empty() {
                unnamed.push(format!("manidext {path}: {}", missing.join(", ")));
            }
        }
        assert!(no_section.is_empty(), "docs/cli.md has no section for: {}", no_section.join(", "));
        assert!(unnamed.is_empty(), "docs/cli.md lacks, in the subcommand's section:\n{}", unnamed.join("\n"));
    }

    #[test]
    fn the_docs_check_finds_sections_and_whole_names() {
        let doc = concat!(
            "# t\n## manidext train\nparent\n## manidext train stage1\n`--steps N`\n",
            "```\n## not a heading\n```\n--frames\n## other\n--resume\n",
        );
        assert_eq!(section(doc, "train").as_deref(), Some("parent\n"));
        let stage1 = section(doc, "train stage1").expect("the section");
        assert!(stage1.contains("## not a heading") && !stage1.contains("--resume"));
        assert!(section(doc, "train stage").is_none());
        assert!(mentions(&stage1, "--steps") && mentions(&stage1, "--frames") && !mentions(&stage1, "--frame"));
        assert!(mentions("[--world|--object-frame]", "--world") && !mentions("--hand-model-fix", "--hand-model"));
        assert!(mentions("manidext merge PARTS... --out DIR", "PARTS"));
    }
}
