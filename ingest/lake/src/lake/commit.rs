//! Commit records (each file's size, blake3 and, for Parquet, its segments'
//! hashes), the snapshot a reader reads, the listing of committed files, and
//! the checked reads: `committed_path` (present, with the recorded size) and
//! `read_verified` (hashes too).

use super::*;

/// A byte range of a committed file and its hash: the range ends at `.0`
/// and starts where the previous one ended (the first at 0); `.1` is the
/// first `SEGMENT_HASH_HEX` hex digits of the range's blake3.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment(pub u64, pub String);

/// One file a commit makes visible. Unknown keys are refused: a damaged
/// key name would otherwise drop its value silently (`segments` has a
/// default).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommitFile {
    /// Path relative to the lake root.
    pub path: String,
    /// Messages (MCAP) or rows (Parquet).
    pub records: u64,
    pub bytes: u64,
    /// blake3 of the whole file.
    pub blake3: String,
    /// Parquet: the file cut at every column chunk's bounds (the last
    /// segment holds the page indexes and the footer), each with its hash,
    /// so a reader verifies what it reads without hashing the whole file.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<Segment>,
}

/// The record that makes a batch visible.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Commit {
    pub batch: String,
    /// Task indices the batch covers (empty for the run batch).
    pub tasks: Vec<u32>,
    pub files: Vec<CommitFile>,
}

pub fn file_digest(path: &Path) -> Result<(u64, String)> {
    let bytes = fs::read(path).at(path)?;
    Ok((bytes.len() as u64, digest(&bytes)))
}

/// blake3 of `bytes`, in hex.
pub fn digest(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex().to_string()
}

/// The short hash a segment records.
pub fn segment_digest(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex()[..SEGMENT_HASH_HEX].to_string()
}

/// `bytes` cut at `bounds` (offsets inside it, any order), each piece with
/// its hash.
pub fn segments_of(bytes: &[u8], bounds: impl IntoIterator<Item = u64>) -> Vec<Segment> {
    let len = bytes.len() as u64;
    let mut ends: BTreeSet<u64> = bounds.into_iter().filter(|&b| b > 0 && b < len).collect();
    ends.insert(len);
    let mut start = 0u64;
    let mut out = Vec::with_capacity(ends.len());
    for end in ends {
        out.push(Segment(end, segment_digest(&bytes[start as usize..end as usize])));
        start = end;
    }
    out
}

impl CommitFile {
    /// The file's segments as (start, end, hash).
    pub fn ranges(&self) -> impl Iterator<Item = (u64, u64, &str)> {
        let starts = std::iter::once(0).chain(self.segments.iter().map(|s| s.0));
        starts.zip(&self.segments).map(|(start, s)| (start, s.0, s.1.as_str()))
    }

    /// Checks `bytes` (the whole file) against the record: size, hash and
    /// every segment. The first difference, as a message.
    pub fn verify(&self, bytes: &[u8]) -> std::result::Result<(), String> {
        if self.is_parquet() && self.segments.is_empty() {
            return Err("its commit record holds no segment hashes for it: the commit record is damaged".into());
        }
        if bytes.len() as u64 != self.bytes {
            return Err(format!("{} bytes where its commit recorded {}", bytes.len(), self.bytes));
        }
        if digest(bytes) != self.blake3 {
            let bad: Vec<String> = self
                .ranges()
                .filter(|(a, b, h)| segment_digest(&bytes[*a as usize..*b as usize]) != *h)
                .map(|(a, b, _)| format!("{a}..{b}"))
                .collect();
            return Err(if bad.is_empty() && self.ranges().next().is_some() {
                "contents differ from the blake3 its commit recorded, though every segment matches: the commit \
                 record is damaged"
                    .to_string()
            } else if bad.is_empty() {
                "contents differ from the blake3 its commit recorded".to_string()
            } else {
                format!("contents differ from the blake3 its commit recorded (bytes {})", bad.join(", "))
            });
        }
        if let Some((a, b, _)) = self.ranges().find(|(a, b, h)| segment_digest(&bytes[*a as usize..*b as usize]) != *h)
        {
            // The file is as committed (its blake3 matches): the record's
            // segment list is what was damaged.
            return Err(format!(
                "bytes {a}..{b} differ from the segment hash its commit recorded, though the file's blake3 matches: \
                 the commit record is damaged"
            ));
        }
        Ok(())
    }

    pub fn is_parquet(&self) -> bool {
        self.path.ends_with(".parquet")
    }

    /// The table a Parquet file belongs to (`tables/TABLE/run=RUN/...`).
    pub fn table(&self) -> Option<EventKind> {
        let mut parts = self.path.split('/');
        (parts.next() == Some("tables")).then(|| parts.next().and_then(EventKind::from_table)).flatten()
    }
}

/// A reader's view of the lake: every run's commit records, read once.
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// (run, its commits in batch order), runs sorted.
    pub runs: Vec<(String, Vec<Commit>)>,
}

impl Snapshot {
    /// Every committed file, with its run and batch.
    pub fn files(&self) -> impl Iterator<Item = (&str, &Commit, &CommitFile)> {
        self.runs
            .iter()
            .flat_map(|(r, cs)| cs.iter().flat_map(move |c| c.files.iter().map(move |f| (r.as_str(), c, f))))
    }
}

/// One committed file, as `magma lake files` lists it: what an outside
/// engine (DuckDB, Polars, Spark) must read, and nothing else, to see the
/// lake a `magma query` started now would see.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct ListedFile {
    pub run: String,
    pub batch: String,
    /// The Parquet table, or `log` for the batch's MCAP log.
    pub table: String,
    /// Relative to the lake root, as in the commit record.
    pub path: String,
    pub records: u64,
    pub bytes: u64,
    pub blake3: String,
}

/// What `Lake::listing` accepts as a table: every Parquet table, and `log`.
pub const LOG_TABLE: &str = "log";

impl Lake {
    /// The commit records of `run`, sorted by batch name.
    pub fn commits(&self, run: &str) -> Result<Vec<Commit>> {
        let dir = self.commits_dir(run);
        if !dir.exists() {
            return Ok(Vec::new());
        }
        let mut names: Vec<PathBuf> = Vec::new();
        for e in fs::read_dir(&dir).at(&dir)? {
            let p = e.at(&dir)?.path();
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if name.ends_with(".json") && !name.starts_with(TMP_PREFIX) {
                names.push(p);
            }
        }
        names.sort();
        names
            .into_iter()
            .map(|p| {
                let text = fs::read(&p).at(&p)?;
                let c: Commit = serde_json::from_slice(&text).map_err(|e| Error::corrupt(&p, e))?;
                // A record is named after its batch.
                if p.file_stem().is_none_or(|s| s.to_string_lossy() != c.batch) {
                    return Err(Error::corrupt(&p, format!("names batch {:?}", c.batch)));
                }
                // Segment bounds rise strictly and end at the file's size:
                // readers slice files by them.
                for f in &c.files {
                    let mut prev = 0;
                    for seg in &f.segments {
                        if seg.0 <= prev || seg.0 > f.bytes {
                            return Err(Error::corrupt(
                                &p,
                                format!("{}: segment bound {} out of order (file of {} bytes)", f.path, seg.0, f.bytes),
                            ));
                        }
                        prev = seg.0;
                    }
                    if !f.segments.is_empty() && prev != f.bytes {
                        return Err(Error::corrupt(
                            &p,
                            format!("{}: segments end at {prev}, not at {} bytes", f.path, f.bytes),
                        ));
                    }
                }
                Ok(c)
            })
            .collect()
    }

    /// Writes a commit record: the batch is visible from its rename on.
    /// One line of JSON (a record of a large batch holds many segments).
    pub fn commit(&self, run: &str, commit: &Commit) -> Result<()> {
        let path = self.commits_dir(run).join(format!("{}.json", commit.batch));
        let mut text = serde_json::to_vec(commit).expect("commit");
        text.push(b'\n');
        write_atomic(&path, &text)
    }

    /// Every run's commit records, as of now: what a reader reads.
    pub fn snapshot(&self) -> Result<Snapshot> {
        let mut out = Snapshot::default();
        for run in self.runs()? {
            let commits = self.commits(&run)?;
            out.runs.push((run, commits));
        }
        Ok(out)
    }

    /// The committed files of `runs` (every run when empty), of one table
    /// (a Parquet table, or `LOG_TABLE`) or all, in snapshot order (run,
    /// batch, file): one snapshot, as a reader takes it, each file checked
    /// there with its recorded size. A batch is listed whole or not at all;
    /// nothing of a run being written past its last commit, nothing stray.
    pub fn listing(&self, runs: &[String], table: Option<&str>) -> Result<Vec<ListedFile>> {
        self.listing_checked(runs, table, true)
    }

    /// `listing`, the files checked there (`present`) or not: the local copy
    /// of a remote lake holds its records, not its files, which the remote
    /// has whole once their record is there.
    pub fn listing_checked(&self, runs: &[String], table: Option<&str>, present: bool) -> Result<Vec<ListedFile>> {
        if let Some(t) = table
            && t != LOG_TABLE
            && EventKind::from_table(t).is_none()
        {
            let mut known: Vec<&str> = EventKind::ALL.iter().map(|k| k.table()).collect();
            known.sort();
            return Err(Error::Usage(format!("unknown table {t:?} (tables: {}, and {LOG_TABLE})", known.join(", "))));
        }
        for r in runs {
            self.require_run(r)?;
        }
        let snap = self.snapshot()?;
        let mut out = Vec::new();
        for (run, commit, f) in snap.files() {
            if !runs.is_empty() && !runs.iter().any(|r| r == run) {
                continue;
            }
            let t = f.table().map_or(LOG_TABLE, |k| k.table());
            if table.is_some_and(|want| want != t) {
                continue;
            }
            if present {
                self.committed_path(f)?;
            }
            out.push(ListedFile {
                run: run.to_string(),
                batch: commit.batch.clone(),
                table: t.to_string(),
                path: f.path.clone(),
                records: f.records,
                bytes: f.bytes,
                blake3: f.blake3.clone(),
            });
        }
        Ok(out)
    }

    /// The path of a committed file after checking that it is there with
    /// the size its commit recorded: what every reader checks before
    /// reading (a stat, not a hash).
    pub fn committed_path(&self, f: &CommitFile) -> Result<PathBuf> {
        let p = self.abs(&f.path);
        match fs::metadata(&p) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(Error::corrupt(&p, format!("a committed file is missing; {}", self.damage_hint(f))))
            }
            Err(e) => Err(Error::Io { path: p, err: e }),
            Ok(m) if m.len() != f.bytes => Err(Error::corrupt(
                &p,
                format!("{} bytes where its commit recorded {}; {}", m.len(), f.bytes, self.damage_hint(f)),
            )),
            Ok(_) => Ok(p),
        }
    }

    /// A committed file's bytes, checked against its whole hash.
    pub fn read_verified(&self, f: &CommitFile) -> Result<Vec<u8>> {
        let p = self.committed_path(f)?;
        let bytes = fs::read(&p).at(&p)?;
        f.verify(&bytes).map_err(|m| Error::corrupt(&p, format!("{m}; {}", self.damage_hint(f))))?;
        Ok(bytes)
    }

    /// What to do about a damaged committed file.
    pub fn damage_hint(&self, f: &CommitFile) -> String {
        let lake = self.root.display();
        if f.is_parquet() {
            format!("`magma lake check --lake {lake} --repair` rebuilds it from the run's MCAP log")
        } else {
            format!(
                "the log is the source of truth and cannot be rebuilt; `magma lake check --lake {lake}` lists the damage"
            )
        }
    }
}
