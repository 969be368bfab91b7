//! Standard output and error for the commands: writes that turn a closed
//! pipe into a quiet exit instead of a panic, the macros every command
//! prints with, the one-line form of an error, and errors of a kind
//! (`usage`, `data`, `internal`) for what the binary itself checks.

use std::path::Path;

use anyhow::Result;

/// The exit status of a command whose standard output was closed by its
/// reader: what a shell reports for `cat` killed by SIGPIPE (128 + 13).
pub const EXIT_CLOSED_PIPE: u8 = 141;

/// Standard output was closed by its reader (`magma query ... | head -1`).
#[derive(Debug)]
pub struct ClosedPipe;

impl std::fmt::Display for ClosedPipe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("standard output was closed")
    }
}

impl std::error::Error for ClosedPipe {}

/// Writes to standard output. A closed pipe is `ClosedPipe`, which ends the
/// command quietly with `EXIT_CLOSED_PIPE`, as `cat` and `grep` end: Rust
/// ignores SIGPIPE, and `println!` would panic. Everything the command
/// wrote to the lake before is committed already.
pub fn write_out(args: std::fmt::Arguments<'_>) -> Result<()> {
    use std::io::Write;
    match std::io::stdout().lock().write_fmt(args) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(ClosedPipe.into()),
        Err(e) => Err(anyhow::Error::new(e).context("writing to standard output")),
    }
}

/// Flushes standard output at the end of a command (a closed pipe is
/// `ClosedPipe`).
pub fn flush_out() -> Result<()> {
    use std::io::Write;
    match std::io::stdout().flush() {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(ClosedPipe.into()),
        r => Ok(anyhow::Context::context(r, "writing to standard output")?),
    }
}

/// Writes to standard error, ignoring failure: progress and the last error
/// line have nowhere else to go, and a closed stderr must not stop a
/// campaign.
pub fn write_err(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let _ = std::io::stderr().lock().write_fmt(args);
}

/// `println!` that returns `ClosedPipe` (with `?`) instead of panicking.
macro_rules! outln {
    () => { $crate::output::write_out(format_args!("\n"))? };
    ($($t:tt)*) => { $crate::output::write_out(format_args!("{}\n", format_args!($($t)*)))? };
}

/// `print!` that returns `ClosedPipe` (with `?`) instead of panicking.
macro_rules! out {
    ($($t:tt)*) => { $crate::output::write_out(format_args!($($t)*))? };
}

/// `eprintln!` that never panics.
macro_rules! errln {
    () => { $crate::output::write_err(format_args!("\n")) };
    ($($t:tt)*) => { $crate::output::write_err(format_args!("{}\n", format_args!($($t)*))) };
}

/// An error as one line: its chain joined, newlines flattened.
pub fn one_line(e: &anyhow::Error) -> String {
    let parts: Vec<String> = e.chain().map(|c| c.to_string()).collect();
    parts.join(": ").replace('\n', " ")
}

/// clap's error as one line, as every other error is: the message, the
/// possible values or the tip it adds, without the usage block
/// (`--help` has it).
pub fn clap_one_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let mut parts: Vec<&str> = Vec::new();
    let mut in_usage = false;
    for l in text.lines().map(str::trim) {
        in_usage = (in_usage || l.starts_with("Usage:")) && !l.is_empty();
        if !in_usage && !l.is_empty() && !l.starts_with("For more information") {
            parts.push(l);
        }
    }
    let mut line = parts.join(" ");
    if !line.starts_with("error:") {
        line = format!("error: {line}");
    }
    line
}

/// The exit status of a failed command, by whose problem the error is
/// (`magma_schemas::ErrorKind::exit_status`): 2 usage, 65 data, 69 model
/// server, 70 a bug, 74 I/O; 1 when no error of a kind says.
pub fn exit_status(e: &anyhow::Error) -> u8 {
    use magma_schemas::ErrorKind;
    for c in e.chain() {
        if let Some(e) = c.downcast_ref::<magma_query::Error>() {
            return e.kind().exit_status();
        }
        if let Some(e) = c.downcast_ref::<magma_collect::Error>() {
            return e.kind().exit_status();
        }
        if let Some(e) = c.downcast_ref::<magma_lake::Error>() {
            return e.kind().exit_status();
        }
        if let Some(e) = c.downcast_ref::<magma_models::Error>() {
            return e.kind().exit_status();
        }
        if c.is::<magma_replay::DataError>() {
            return ErrorKind::Usage.exit_status();
        }
        if c.is::<std::io::Error>() {
            return ErrorKind::Io.exit_status();
        }
    }
    1
}

/// A request that cannot be served as asked (exit status 2).
pub fn usage(message: impl std::fmt::Display) -> anyhow::Error {
    magma_collect::Error::Usage(message.to_string()).into()
}

/// Data at `path` that is not what it should be (exit status 65).
pub fn data(path: &Path, message: impl std::fmt::Display) -> anyhow::Error {
    magma_collect::Error::corrupt(path, message).into()
}

/// A broken invariant of this program's own (exit status 70).
pub fn internal(message: impl std::fmt::Display) -> anyhow::Error {
    magma_collect::Error::Internal(message.to_string()).into()
}
