//! The `magma` command line: parses the flags (`cli`) and hands each
//! subcommand to its module (`commands`, `demo`), which calls the libraries
//! and prints; all logic lives in the libraries. An error is one line on
//! standard error and an exit status of its kind (`output::exit_status`).

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

#[macro_use]
mod output;
mod campaign;
mod cli;
mod commands;
mod demo;
mod progress;

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;

use crate::cli::{Cli, Command, ExportCommand, LakeCommand, ReplayCommand, ReproduceCommand};
use crate::commands::{collect, fit, lake, remote, sql, world};
use crate::output::{ClosedPipe, EXIT_CLOSED_PIPE};

/// mimalloc instead of glibc's malloc: query execution allocates and frees
/// small buffers per batch and per group (BENCHMARKS.md, metrics profile).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// No transparent huge pages for this process. Where the system's policy
/// lets them (`madvise` or `always`), anonymous memory faults in 2 MiB
/// pages, each zeroed whole by the kernel on first touch: on a
/// 10M-transition lake `magma metrics` spent a sixth of its samples in
/// `clear_page_erms` under `do_huge_pmd_anonymous_page` (hash tables and
/// batches that are built, freed and rebuilt). With this call: 9.5 s of
/// system time against 16 to 18 s, and 21 to 24 s of wall time against 29 s
/// (BENCHMARKS.md).
#[allow(unsafe_code)]
fn no_transparent_huge_pages() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with PR_SET_THP_DISABLE takes integer arguments only
    // and changes nothing but this process's page-size policy.
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}

fn main() -> ExitCode {
    no_transparent_huge_pages();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // `--help` and `--version` print to standard output and succeed,
        // as clap's own exit does, even when the reader has left.
        Err(e) if !e.use_stderr() => {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            errln!("{}", output::clap_one_line(&e));
            return ExitCode::from(magma_schemas::ErrorKind::Usage.exit_status());
        }
    };
    match run(cli).and_then(|()| output::flush_out()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.chain().any(|c| c.is::<ClosedPipe>()) => ExitCode::from(EXIT_CLOSED_PIPE),
        Err(e) => {
            errln!("error: {}", output::one_line(&e));
            ExitCode::from(output::exit_status(&e))
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scenarios(a) => world::scenarios(a),
        Command::Task(a) => world::task(a),
        Command::Gen(a) => collect::gen_command(a),
        Command::Eval(a) => collect::eval(a),
        Command::Calibrate(a) => fit::calibrate(a),
        Command::Reproduce { command: ReproduceCommand::Table2(a) } => fit::reproduce_table2(a),
        Command::Lake { command } => match command {
            LakeCommand::Rebuild(a) => lake::rebuild_command(a),
            LakeCommand::Check(a) => lake::check_command(a),
            LakeCommand::Files(a) => lake::files(a),
            LakeCommand::Views(a) => lake::views(a),
            LakeCommand::DropRun(a) => lake::drop_run(a),
            LakeCommand::Push(a) => remote::push(a),
        },
        Command::Replay { command } => match command {
            ReplayCommand::State(a) => lake::replay_state(a),
            ReplayCommand::Verify(a) => lake::replay_verify(a),
        },
        Command::Query(a) => sql::query(a),
        Command::Metrics(a) => sql::metrics(a),
        Command::Export { command } => match command {
            ExportCommand::Sft(a) => sql::export(a),
            ExportCommand::Verify(a) => sql::verify(a),
        },
        Command::Report(a) => sql::report(a),
        Command::Demo(a) => demo::demo(a),
    }
}
