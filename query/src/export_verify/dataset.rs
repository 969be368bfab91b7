//! Reading an exported dataset as the Hub does: the card's `data_files` globs,
//! the shards they match (Parquet through arrow/parquet, JSON Lines through
//! zstd and serde_json), each shard's rows as JSON objects in chunks.

use super::*;

pub(super) fn io(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io { path: p.to_path_buf(), message: e.to_string() }
}

/// The `path:` globs of the card's front matter (the Hub's `data_files`).
pub(super) fn card_globs(card: &str) -> Vec<String> {
    let Some(rest) = card.strip_prefix("---\n") else { return vec![] };
    let front = rest.split("\n---").next().unwrap_or("");
    front
        .lines()
        .filter_map(|l| l.trim().trim_start_matches("- ").strip_prefix("path:"))
        .map(|p| p.trim().trim_matches('"').to_string())
        .collect()
}

/// `name` against a glob with `*` wildcards (the Hub's `data_files`).
pub(super) fn glob_matches(glob: &str, name: &str) -> bool {
    let parts: Vec<&str> = glob.split('*').collect();
    if parts.len() == 1 {
        return glob == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || name.len() < first.len() + last.len() || !name.ends_with(last) {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for p in &parts[1..parts.len() - 1] {
        match rest.find(p) {
            Some(i) => rest = &rest[i + p.len()..],
            None => return false,
        }
    }
    true
}

/// Every file under `dir`, relative to it, sorted.
pub(super) fn files_under(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).map_err(|e| io(&d, e))? {
            let p = e.map_err(|e| io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if let Ok(rel) = p.strip_prefix(dir) {
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Rows per chunk of a shard: the unit the rows are checked in, so memory
/// holds a chunk's rows (prompts included), not the dataset's.
pub(super) const CHUNK_ROWS: usize = 2048;

pub(super) fn objects(path: &Path, values: Vec<Value>, first: usize) -> Result<Vec<serde_json::Map<String, Value>>> {
    values
        .into_iter()
        .enumerate()
        .map(|(i, v)| match v {
            Value::Object(m) => Ok(m),
            _ => Err(io(path, format!("row {} is not an object", first + i))),
        })
        .collect()
}

/// The rows of one shard as JSON objects (column names as keys), in chunks
/// of `CHUNK_ROWS`, handed to `f` in order; only `columns` when given.
pub(super) fn scan_shard(
    path: &Path,
    columns: Option<&[&str]>,
    f: &mut dyn FnMut(Vec<serde_json::Map<String, Value>>) -> Result<()>,
) -> Result<()> {
    let name = path.to_string_lossy();
    if name.ends_with(".parquet") {
        let file = fs::File::open(path).map_err(|e| io(path, e))?;
        let mut b = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| io(path, e))?;
        if let Some(cols) = columns {
            let roots: Vec<usize> = b
                .schema()
                .fields()
                .iter()
                .enumerate()
                .filter(|(_, f)| cols.contains(&f.name().as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = parquet::arrow::ProjectionMask::roots(b.parquet_schema(), roots);
            b = b.with_projection(mask);
        }
        let mut done = 0;
        for batch in b.with_batch_size(CHUNK_ROWS).build().map_err(|e| io(path, e))? {
            let batch = batch.map_err(|e| io(path, e))?;
            let mut buf = Vec::new();
            let mut w = arrow::json::WriterBuilder::new()
                .with_explicit_nulls(true)
                .build::<_, arrow::json::writer::JsonArray>(&mut buf);
            w.write(&batch).map_err(|e| io(path, e))?;
            w.finish().map_err(|e| io(path, e))?;
            let values: Vec<Value> =
                if buf.is_empty() { vec![] } else { serde_json::from_slice(&buf).map_err(|e| io(path, e))? };
            let n = values.len();
            f(objects(path, values, done)?)?;
            done += n;
        }
        Ok(())
    } else if name.ends_with(".jsonl.zst") || name.ends_with(".jsonl") {
        use std::io::BufRead;
        let file = fs::File::open(path).map_err(|e| io(path, e))?;
        let reader: Box<dyn BufRead> = if name.ends_with(".zst") {
            Box::new(std::io::BufReader::new(zstd::Decoder::new(file).map_err(|e| io(path, e))?))
        } else {
            Box::new(std::io::BufReader::new(file))
        };
        let (mut chunk, mut done) = (Vec::new(), 0);
        for (i, line) in reader.lines().enumerate() {
            let line = line.map_err(|e| io(path, e))?;
            if line.trim().is_empty() {
                continue;
            }
            let mut v: Value = serde_json::from_str(&line).map_err(|e| io(path, format!("line {}: {e}", i + 1)))?;
            if let (Some(cols), Value::Object(m)) = (columns, &mut v) {
                m.retain(|k, _| cols.contains(&k.as_str()));
            }
            chunk.push(v);
            if chunk.len() == CHUNK_ROWS {
                let n = chunk.len();
                f(objects(path, std::mem::take(&mut chunk), done)?)?;
                done += n;
            }
        }
        if !chunk.is_empty() {
            f(objects(path, chunk, done)?)?;
        }
        Ok(())
    } else {
        Err(Error::Usage(format!("{}: not a Parquet or JSON lines shard", path.display())))
    }
}

/// `train-00001-of-00004.parquet` -> (1, 4).
pub(super) fn shard_numbers(name: &str) -> Option<(u32, u32)> {
    let stem = name.strip_prefix("data/train-")?;
    let (i, rest) = stem.split_once("-of-")?;
    let n = rest.split('.').next()?;
    Some((i.parse().ok()?, n.parse().ok()?))
}
