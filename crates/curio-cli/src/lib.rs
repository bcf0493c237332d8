//! Curio's command line as a library: every command of the `curio` binary (evaluations, sweeps,
//! Slurm plans and jobs, merges, comparisons, benchmarks, `ask`, feature extraction, weights),
//! run with a [`Registry`] that a third party may extend.
//!
//! A crate with its own query strategy gets the whole command line from a five-line binary:
//!
//! ```no_run
//! fn register(r: &mut curio_registry::Registry) {
//!     // r.register_query("my-strategy", ...);
//! }
//! fn main() -> std::process::ExitCode {
//!     curio_cli::main_with(register)
//! }
//! ```
//!
//! `cargo xtask` parses the same [`Command`]s and calls [`run`].
#![deny(missing_docs)]

mod ask;
mod bench;
pub mod cli;
mod evaluate;
mod figure;
mod label_studio;
pub mod predict;
mod session;
mod tools;
mod web;

use std::path::Path;
use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};
pub use cli::{Cli, Command};
pub use curio_registry::Registry;

/// Every kind Curio ships (its crates' components and the worked `diverse-curiosity`
/// example), plus what `register` adds.
pub fn registry_with(register: impl FnOnce(&mut Registry)) -> Registry {
    let mut r = Registry::with_builtins();
    curio_query_diverse::register(&mut r);
    register(&mut r);
    r
}

/// The text `--help` ends with: the registered kinds of every role.
pub fn kinds_help(registry: &Registry) -> String {
    format!(
        "Registered kinds (`curio list`):\n{}",
        tools::list(registry)
    )
}

/// Parse the process's arguments as a `P` whose `--help` also lists `registry`'s kinds.
/// Exits (as clap does) on `--help`, `--version` or bad arguments.
pub fn parse_args<P: CommandFactory + FromArgMatches>(registry: &Registry) -> P {
    let matches = P::command().after_help(kinds_help(registry)).get_matches();
    P::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
}

/// The `curio` binary: build the registry (every built-in kind, then `register`'s), parse the
/// command line and run it. Errors are printed with their causes; the exit code is 0 on
/// success, 130 when an evaluation was interrupted (Ctrl-C, SIGTERM), 1 otherwise.
pub fn main_with(register: impl FnOnce(&mut Registry)) -> ExitCode {
    let registry = registry_with(register);
    let cli: Cli = parse_args(&registry);
    let cache = curio_weights::cache_dir(cli.cache_dir.as_deref());
    exit_code(run(cli.cmd, &cache, &registry))
}

/// Print an error (with its causes) and turn the outcome into the process's exit code.
pub fn exit_code(outcome: anyhow::Result<()>) -> ExitCode {
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            let interrupted = e.chain().any(|c| {
                c.is::<Interrupted>()
                    || matches!(
                        c.downcast_ref::<curio_eval::EvalError>(),
                        Some(curio_eval::EvalError::Interrupted { .. })
                    )
                    || matches!(
                        c.downcast_ref::<curio_features::FeatureError>(),
                        Some(curio_features::FeatureError::Stopped(_))
                    )
            });
            ExitCode::from(if interrupted { 130 } else { 1 })
        }
    }
}

/// A command stopped by Ctrl-C, with what was kept and how to resume (exit status 130).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Interrupted(pub String);

/// Run one command with `registry`, weights and features cached under `cache`.
pub fn run(cmd: Command, cache: &Path, registry: &Registry) -> anyhow::Result<()> {
    use cli::SlurmCmd;
    curio_core::kernels::setting().map_err(anyhow::Error::msg)?;
    match cmd {
        Command::Eval { out, inputs } => {
            // Without --out, --slurm DIR is given (clap requires one): the plan holds the output.
            let out = out
                .or_else(|| inputs.slurm.slurm.clone())
                .unwrap_or_default();
            evaluate::eval(cache, &inputs, &out, registry)
        }
        Command::Sweep { out, inputs } => evaluate::sweep(cache, &inputs, &out, registry),
        Command::Merge { dir } => evaluate::merge(&dir, registry),
        Command::Compare { first, second } => evaluate::compare(&first, &second),
        Command::List => {
            print!("{}", tools::list(registry));
            Ok(())
        }
        Command::Bench(args) => bench::run(&args, cache, registry),
        Command::FigureMnist { config, root, out } => figure::run(&config, root, &out),
        Command::Weights { cmd } => tools::weights(cache, cmd),
        Command::Classify { images, input_size } => tools::classify(cache, &images, input_size),
        Command::Predict {
            state,
            config,
            images,
        } => {
            let p = predict::predict(cache, config.as_deref(), &state, &images, registry)?;
            print!("{}", predict::lines(&p));
            Ok(())
        }
        Command::Extract {
            config,
            root,
            out,
            skip_unreadable,
            chunk_size,
        } => tools::extract(
            cache,
            &config,
            root,
            &out,
            skip_unreadable,
            chunk_size,
            registry,
        ),
        Command::Data => {
            println!("{}", curio_data::fetch::fashion_mnist(cache)?.display());
            Ok(())
        }
        Command::Ask(a) => tools::ask(cache, a, registry),
        Command::LabelStudio(a) => tools::label_studio(cache, a, registry),
        Command::Slurm { cmd } => match cmd {
            SlurmCmd::Extract { dir } => {
                for f in curio_slurm::extract(&dir, registry)? {
                    println!("{}", f.display());
                }
                Ok(())
            }
            SlurmCmd::Task { dir, task } => curio_slurm::run_task(&dir, task, registry)
                .map(drop)
                .map_err(Into::into),
            SlurmCmd::Merge { dir } => evaluate::merge(&dir, registry),
        },
    }
}
