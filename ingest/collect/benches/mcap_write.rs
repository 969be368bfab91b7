//! MCAP write throughput of the lake's writer against the raw `mcap` crate
//! writing the same messages (same bytes, same channels, same options), side
//! by side. The messages come from a real rollout collection.

use std::hint::black_box;
use std::io::Cursor;
use std::sync::Arc;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use magma_collect::collect::{TaskRun, collect_rollout};
use magma_collect::plan::Plan;
use magma_lake::batch::VecSink;
use magma_lake::mcap_log::{McapLog, write_options};
use magma_lake::record::Recorder;
use magma_models::models::parse_policy;
use magma_replay::Data;
use magma_schemas::events::{EVENTS_VERSION, Event, EventKind};

fn events(tasks: u32) -> Vec<(u64, Event)> {
    let policy = parse_policy("noisy-oracle:small").unwrap();
    let mut sink = VecSink::default();
    for t in Plan::round_robin(tasks).tasks() {
        let spec = Arc::new(t.spec(1, true, Data::embedded()).unwrap());
        let mut rec = Recorder::new("bench", t.index, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, 1, policy.as_ref());
        collect_rollout(&mut tr, &t).unwrap();
    }
    sink.0
}

fn raw_mcap(encoded: &[(u64, EventKind, Vec<u8>)]) -> usize {
    let mut w = write_options().create(Cursor::new(Vec::new())).unwrap();
    let meta = [("events_version".to_string(), EVENTS_VERSION.to_string())].into_iter().collect();
    let mut ids = std::collections::BTreeMap::new();
    for k in EventKind::ALL {
        let schema = serde_json::to_vec(&k.json_schema()).unwrap();
        let sid = w.add_schema(k.name(), "jsonschema", &schema).unwrap();
        ids.insert(k, w.add_channel(sid, &k.topic(), "json", &meta).unwrap());
    }
    for (seq, (t, k, data)) in encoded.iter().enumerate() {
        let header =
            mcap::records::MessageHeader { channel_id: ids[k], sequence: seq as u32, log_time: *t, publish_time: *t };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner().len()
}

fn bench(c: &mut Criterion) {
    let evs = events(70);
    let encoded: Vec<(u64, EventKind, Vec<u8>)> = evs.iter().map(|(t, e)| (*t, e.kind(), e.to_message())).collect();
    let bytes: u64 = encoded.iter().map(|(_, _, d)| d.len() as u64).sum();
    let mut g = c.benchmark_group("mcap_write");
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("raw_mcap_crate", |b| b.iter(|| black_box(raw_mcap(&encoded))));
    g.bench_function("lake_writer_encoded", |b| {
        b.iter(|| {
            let mut log = McapLog::new(Cursor::new(Vec::new())).unwrap();
            for (t, k, d) in &encoded {
                log.write_encoded(*k, *t, d).unwrap();
            }
            black_box(log.finish().unwrap().into_inner().len())
        })
    });
    g.bench_function("lake_writer_with_json_encoding", |b| {
        b.iter(|| {
            let mut log = McapLog::new(Cursor::new(Vec::new())).unwrap();
            for (t, e) in &evs {
                log.write(*t, e).unwrap();
            }
            black_box(log.finish().unwrap().into_inner().len())
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(15).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
