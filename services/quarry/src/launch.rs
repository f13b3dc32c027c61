//! `quarry launch SPEC`: validates the spec, builds its synthetic store when asked and missing,
//! and hands over to the launcher; `quarry serve <role>` runs one of the processes it starts.

use std::ffi::OsString;
use std::process::ExitCode;

use anyhow::{Context, Result};

use crate::cli::{CodecArg, EncodeArgs, LaunchArgs, PresetArg, SynthArgs};

/// `quarry serve <role> <flags>`: enters the service's own command line.
pub fn serve(args: &[OsString]) -> ExitCode {
    let Some(role) = args.first().and_then(|r| r.to_str()) else {
        eprintln!("error: quarry serve <miner|decoder|feature-cache|refresher|null-trainer|trainer> [flags]");
        return ExitCode::FAILURE;
    };
    let argv = std::iter::once(OsString::from(format!("quarry serve {role}"))).chain(args[1..].iter().cloned());
    // Started from /proc/self/exe, every process would be called `exe` in top and ps: named by
    // its role instead (the kernel keeps 15 bytes).
    if let Ok(name) = std::ffi::CString::new(format!("q-{role}").into_bytes().into_iter().take(15).collect::<Vec<u8>>())
    {
        // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes, which `name` is.
        unsafe { libc::prctl(libc::PR_SET_NAME, name.as_ptr() as libc::c_ulong, 0, 0, 0) };
    }
    match role {
        "miner" => quarry_miner::cli::main_from(argv),
        "decoder" => quarry_decoder::cli::main_from(argv),
        "feature-cache" => quarry_feature_cache::cli::main_from(argv),
        "null-trainer" => quarry_null_trainer::cli::main_from(argv),
        "trainer" => quarry_trainer::cli::main_from(argv),
        "refresher" => quarry_refresher::cli::main_from(argv),
        other => {
            eprintln!(
                "error: quarry serve: unknown role `{other}` (miner, decoder, feature-cache, refresher, null-trainer, trainer)"
            );
            ExitCode::FAILURE
        }
    }
}

/// `quarry launch`.
pub fn run(args: &LaunchArgs) -> Result<()> {
    quarry_ipc::quiet_logs();
    let launch =
        quarry_launcher::Launch::from_file(&args.spec, args.run_id.as_deref())?.on_hosts(quarry_launcher::Hosts {
            nodes: args.nodes,
            node_rank: args.node_rank,
            master: args.master.clone(),
        })?;
    let run = &launch.spec.run;
    if let Some(preset) = &run.synth {
        if !run.store.join("manifest.toml").exists() {
            let preset = match preset.as_str() {
                "tiny" => PresetArg::Tiny,
                "small" => PresetArg::Small,
                _ => PresetArg::Full,
            };
            eprintln!("building the {preset:?} synthetic world into {} (once)", run.store.display());
            crate::synth::run(&SynthArgs {
                out: run.store.clone(),
                preset,
                images: None,
                seed: run.seed,
                metadata_only: false,
                width: 240,
                encode: EncodeArgs { codec: CodecArg::Jpeg, quality: 90, zstd_level: 3, resume: true },
            })?;
        }
    }
    let exe = quarry_launcher::own_exe().context("locating the quarry executable")?;
    let opts = quarry_launcher::Options {
        exe,
        log_dir: args.log_dir.clone().unwrap_or_else(|| std::path::Path::new("runs/launch").join(&launch.run_id)),
        progress: !args.no_progress && crate::progress::live(),
        resume: args.resume,
        force: args.force,
    };
    let host = if launch.hosts.nodes > 1 {
        format!(" (host {} of {})", launch.hosts.node_rank, launch.hosts.nodes)
    } else {
        String::new()
    };
    let s = &launch.spec;
    let bound = match s.cache.max_age_steps {
        Some(a) => format!("rows at most {a} steps older than the step that trains them, "),
        None => String::new(),
    };
    eprintln!(
        "launching run `{}`{host}: {} miner(s) ({bound}at most {} steps ahead of the trainer), {} decoder(s), feature cache, {} trainer; logs in {}",
        launch.run_id,
        s.miners.count,
        s.miners.lead_steps(s.run.tuples_per_step, s.cache.max_age_steps),
        s.decoders.count,
        s.trainer.kind,
        opts.log_dir.display()
    );
    let summary = quarry_launcher::run(&launch, &opts, quarry_ipc::stop_flag())?;
    if summary.cleaned_at_start > 0 {
        eprintln!("(cleaned {} shared-memory leftovers of a killed run at start)", summary.cleaned_at_start);
    }
    println!("{summary}");
    Ok(())
}
