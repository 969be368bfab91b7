//! Whose problem an error is, shared by every crate's error type so that the
//! CLI's exit status means the same thing whichever layer failed.

/// Whose problem an error is; the CLI's exit status tells them apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// The request or a file the user wrote.
    Usage,
    /// A lake's content (or a dataset's) is damaged or inconsistent.
    Data,
    /// Reading or writing the file system failed.
    Io,
    /// A model server (or an object store) is down or refuses.
    Unavailable,
    /// A bug of this program's.
    Internal,
}

impl ErrorKind {
    /// The process exit status for this kind: 2 for usage, as clap exits
    /// on a bad flag, and the others after BSD's sysexits.h (`EX_DATAERR`,
    /// `EX_IOERR`, `EX_UNAVAILABLE`, `EX_SOFTWARE`).
    pub fn exit_status(self) -> u8 {
        match self {
            ErrorKind::Usage => 2,
            ErrorKind::Data => 65,
            ErrorKind::Io => 74,
            ErrorKind::Unavailable => 69,
            ErrorKind::Internal => 70,
        }
    }
}

/// One line whatever a message quotes: a damaged file's bytes (a field
/// name with a newline in it, found by the fuzzer) stay escaped.
pub fn escape_lines(message: impl std::fmt::Display) -> String {
    message.to_string().replace('\n', "\\n").replace('\r', "\\r")
}
