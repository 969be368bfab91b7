//! Unit tests of `snapshot`.

use super::*;

#[test]
fn a_range_touches_the_segments_it_overlaps() {
    let e = Entry {
        meta: ObjectMeta {
            location: Path::from("x"),
            last_modified: Default::default(),
            size: 100,
            e_tag: None,
            version: None,
        },
        fs_path: PathBuf::from("/x"),
        source: Path::from("x"),
        segments: vec![(0, 4, String::new()), (4, 40, String::new()), (40, 100, String::new())],
        whole: None,
        verified: (0..3).map(|_| AtomicBool::new(false)).collect(),
    };
    let check = |r: Range<u64>, want: Range<usize>| assert_eq!(e.overlapping(&r), want, "{r:?}");
    check(0..4, 0..1);
    check(4..40, 1..2);
    check(3..5, 0..2);
    check(92..100, 2..3);
    check(0..100, 0..3);
    check(10..10, 1..2);
    check(100..100, 3..3);
}

/// A remote file read through the store: every range equal to the
/// file's bytes, whether its segments were read before or not, from a
/// file read whole (small) or by segment (large); a damaged segment
/// fails the read that touches it and no other.
#[test]
fn remote_reads_are_the_file_s_bytes_and_checked() {
    use object_store::memory::InMemory;
    use object_store::{ObjectStoreExt, PutPayload};
    let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
    let url = crate::remote::S3Url { bucket: "b".into(), prefix: "p".into() };
    for size in [(REMOTE_WHOLE_BYTES / 2) as usize, 3 << 20] {
        let blob: Vec<u8> = (0..size).map(|i| (i * 7 % 251) as u8).collect();
        let bounds = [4, 1000, size as u64 / 3, size as u64 / 2, size as u64 - 10];
        let rel = "tables/nodes/run=r/b.parquet";
        let f = CommitFile {
            path: rel.into(),
            records: 1,
            bytes: size as u64,
            blake3: magma_lake::lake::digest(&blob),
            segments: magma_lake::lake::segments_of(&blob, bounds),
        };
        let mut damaged = blob.clone();
        damaged[size / 2 + 5] ^= 1;
        for (bytes, intact) in [(&blob, true), (&damaged, false)] {
            let mem = Arc::new(InMemory::new());
            rt.block_on(mem.put(&url.key(rel), PutPayload::from(bytes.clone()))).unwrap();
            let root = PathBuf::from("/copy");
            let store = SnapshotStore::remote(root.clone(), vec![(root.join(rel), &f)], mem, &url).unwrap();
            let location = store_path(&root.join(rel)).unwrap();
            let s = size as u64;
            let asks: Vec<Vec<Range<u64>>> = vec![
                vec![s - 8..s],
                vec![0..4, 2..900, 999..1001],
                vec![10..10, s..s, 0..s / 3 + 1],
                vec![s / 2 - 3..s / 2 + 3],
                vec![0..s],
            ];
            for ranges in asks {
                let got = rt.block_on(store.get_ranges(&location, &ranges));
                let touches_damage = ranges.iter().any(|r| r.start < s - 10 && r.end > s / 2);
                let whole_read = s <= REMOTE_WHOLE_BYTES;
                if intact || !(touches_damage || whole_read) {
                    let got = got.unwrap_or_else(|e| panic!("{size} {ranges:?}: {e}"));
                    for (r, b) in ranges.iter().zip(got) {
                        assert_eq!(&b[..], &blob[r.start as usize..r.end as usize], "{size} {r:?}");
                    }
                } else {
                    let e = got.expect_err("a damaged segment read");
                    assert!(e.to_string().contains("differ from the hash"), "{e}");
                }
            }
        }
    }
}

#[test]
fn write_targets_are_local_paths_unless_another_scheme() {
    let check = |url: &str, want: Option<&str>| assert_eq!(local_path(url), want.map(PathBuf::from), "{url}");
    check("file:///lake/x.csv", Some("/lake/x.csv"));
    check("/lake/x.csv", Some("/lake/x.csv"));
    check("rel/x.csv", Some("rel/x.csv"));
    check("s3://bucket/x.csv", None);
}
