//! `magma report` end to end: the report of a small lake (magma-gen,
//! best-of-n, no-reexec and a run whose policy a loopback stub serves) opens
//! in headless Chromium, driven over chromedriver's WebDriver protocol, with
//! no console error, every chart drawn, a task's tree with exactly its
//! `nodes` rows, and a node's panel showing the chat its policy call was
//! given and the text `magma replay state` prints; the report references
//! nothing outside its folder, repeats byte for byte, and bad input gives a
//! one-line error or an honest empty report.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use magma_models::openai_stub::{Reply, Stub};
use magma_tests::{Run, assert_one_line_error, browser_or_skip, digests, query_json, run, scratch, workspace_root};
use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_magma");

/// The test lake (built once per process) and the report of its four runs.
struct Fixture {
    lake: PathBuf,
    report: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = scratch("report", "fixture");
        let lake = dir.join("lake");
        let l = lake.to_str().unwrap();
        let collect = |args: &[&str]| {
            let mut all = vec!["gen", "--lake", l];
            all.extend_from_slice(args);
            let r = run(BIN, &all);
            assert_eq!(r.code, 0, "{r:?}");
        };
        collect(&["--run", "mg", "--collector", "magma-gen", "--branching", "2", "--tasks", "14", "--seed", "3"]);
        collect(&[
            "--run",
            "bn",
            "--collector",
            "best-of-n",
            "--policy",
            "noisy-oracle:large",
            "--tasks",
            "7",
            "--seed",
            "3",
        ]);
        collect(&["--run", "nr", "--collector", "no-reexec", "--tasks", "7", "--seed", "3"]);
        // A served policy (a stub on loopback) reports latency and tokens.
        let stub = Stub::start(|i, _| {
            Reply::Raw(
                json!({
                    "choices": [{ "message": { "role": "assistant", "content": format!("I am not sure ({i}).") } }],
                    "usage": { "prompt_tokens": 100 + i, "completion_tokens": 7 },
                })
                .to_string(),
            )
        });
        let spec = format!("openai:{}#stub-model", stub.base_url());
        collect(&["--run", "sv", "--collector", "rollout", "--tasks", "3", "--seed", "3", "--policy", &spec]);
        drop(stub);
        let report = dir.join("report");
        let r = report_of_four_runs(l, &report);
        assert_eq!(r.code, 0, "{r:?}");
        assert!(r.stdout.contains("report of 4 runs, 31 tasks"), "{}", r.stdout);
        Fixture { lake, report }
    })
}

// ---- WebDriver (W3C) over chromedriver, with ureq ----------------------

struct Driver {
    child: Child,
    base: String,
    session: String,
    agent: ureq::Agent,
}

impl Driver {
    /// Starts chromedriver on a free loopback port and a headless Chromium
    /// session with a fresh profile.
    fn start(chromium: &Path, chromedriver: &Path, profile: &Path) -> Driver {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(120)))
            .build()
            .into();
        let mut d = Driver { child, base: format!("http://127.0.0.1:{port}"), session: String::new(), agent };
        let t0 = Instant::now();
        while d.agent.get(&format!("{}/status", d.base)).call().is_err() {
            assert!(t0.elapsed() < Duration::from_secs(30), "chromedriver did not come up");
            std::thread::sleep(Duration::from_millis(100));
        }
        let args = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--window-size=1500,1100",
            &format!("--user-data-dir={}", profile.display()),
        ];
        let caps = json!({ "capabilities": { "alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": { "binary": chromium, "args": args },
            "goog:loggingPrefs": { "browser": "ALL", "performance": "ALL" },
        }}});
        let v = d.call("POST", "/session", Some(caps));
        d.session = v["sessionId"].as_str().expect("a session id").to_string();
        d
    }

    /// One WebDriver command; its `value`, panicking on a WebDriver error.
    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let url = if path == "/session" {
            format!("{}{path}", self.base)
        } else {
            format!("{}/session/{}{path}", self.base, self.session)
        };
        let resp = match method {
            "GET" => self.agent.get(&url).call(),
            "DELETE" => self.agent.delete(&url).call(),
            _ => self
                .agent
                .post(&url)
                .header("Content-Type", "application/json")
                .send(body.unwrap_or(json!({})).to_string()),
        };
        let mut resp = resp.unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let text = resp.body_mut().with_config().limit(64 << 20).read_to_string().expect("a WebDriver reply");
        let v: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{method} {path}: {e}: {text}"));
        if v["value"]["error"].is_string() {
            panic!("{method} {path}: {}: {}", v["value"]["error"], v["value"]["message"]);
        }
        v["value"].clone()
    }

    fn goto(&self, url: &str) {
        self.call("POST", "/url", Some(json!({ "url": url })));
    }

    fn script(&self, js: &str) -> Value {
        self.call("POST", "/execute/sync", Some(json!({ "script": js, "args": [] })))
    }

    /// Polls `js` until it returns something other than null/false, or fails
    /// after `secs` saying `what`.
    fn wait(&self, js: &str, secs: u64, what: &str) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.script(js);
            if !(v.is_null() || v == json!(false)) {
                return v;
            }
            assert!(t0.elapsed() < Duration::from_secs(secs), "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn click(&self, css: &str) {
        let e = self.call("POST", "/element", Some(json!({ "using": "css selector", "value": css })));
        let id = e.as_object().and_then(|o| o.values().next()).and_then(Value::as_str).expect("an element id");
        self.call("POST", &format!("/element/{id}/click"), None);
    }

    fn screenshot(&self, path: &Path) {
        let b64 = self.call("GET", "/screenshot", None);
        std::fs::write(path, decode_base64(b64.as_str().expect("base64"))).unwrap();
    }

    /// The entries of log `kind` (`browser`: the console; `performance`:
    /// DevTools events) since the last read, by chromedriver's legacy log
    /// endpoint (W3C has none).
    fn log(&self, kind: &str) -> Vec<Value> {
        self.call("POST", "/se/log", Some(json!({ "type": kind }))).as_array().cloned().unwrap_or_default()
    }

    /// Every URL that a document whose URL starts with `prefix` requested
    /// so far (DevTools' `Network.requestWillBeSent`; the browser's own
    /// pages, such as the new-tab page it starts on, are other documents).
    fn requested(&self, prefix: &str) -> Vec<String> {
        self.log("performance")
            .iter()
            .filter_map(|e| serde_json::from_str::<Value>(e["message"].as_str()?).ok())
            .filter(|m| m["message"]["method"] == "Network.requestWillBeSent")
            .map(|m| m["message"]["params"].clone())
            .filter(|p| p["documentURL"].as_str().is_some_and(|u| u.starts_with(prefix)))
            .filter_map(|p| p["request"]["url"].as_str().map(str::to_string))
            .collect()
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        if !self.session.is_empty() {
            let _ = self.agent.delete(&format!("{}/session/{}", self.base, self.session)).call();
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn decode_base64(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = s.bytes().filter(|c| !c.is_ascii_whitespace() && *c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let v: Vec<u32> = chunk.iter().map(|&c| u32::from(val(c))).collect();
        let n = v.iter().enumerate().fold(0u32, |acc, (i, x)| acc | (x << (18 - 6 * i)));
        out.extend_from_slice(&n.to_be_bytes()[1..chunk.len()]);
    }
    out
}

fn one(lake: &Path, sql: &str) -> Value {
    query_json(BIN, lake.to_str().unwrap(), sql).into_iter().next().expect("a row")
}

/// Severe console entries (errors, failed loads), as text.
fn errors(log: &[Value]) -> Vec<String> {
    log.iter().filter(|e| e["level"] == "SEVERE").map(|e| e["message"].to_string()).collect()
}

#[test]
fn the_report_opens_in_chromium_with_charts_trees_and_each_nodes_chat_and_replayed_state() {
    let Some((chromium, chromedriver)) = browser_or_skip("the_report_opens_in_chromium") else { return };
    let f = fixture();
    let profile = scratch("report", "chromium-profile");
    let d = Driver::start(&chromium, &chromedriver, &profile);
    let index = f.report.join("index.html").canonicalize().unwrap();
    let base = format!("file://{}", index.display());
    d.goto(&base);

    // Every chart drawn: an SVG with marks in each, the served one too.
    let charts = ["coverage-scenario", "coverage-stage", "stops", "failures", "depth", "served"];
    for c in charts {
        let marks = d.wait(
            &format!(
                "const s = document.querySelector('#chart-{c} svg.marks');
                 const n = s ? s.querySelectorAll('.mark-rect path, .mark-line path, .mark-symbol path, .mark-rule line, .mark-rule path').length : 0;
                 return n > 0 ? n : null;"
            ),
            30,
            &format!("chart {c}"),
        );
        assert!(marks.as_u64().unwrap() > 0, "{c}");
    }
    // Table 2 as `magma metrics` has it: one column per run.
    let heads = d.script("return document.querySelectorAll('#table2-table thead th').length");
    assert_eq!(heads, json!(5));
    let positives = one(&f.lake, "SELECT value FROM budget WHERE run = 'mg' AND resource = 'positive_examples'");
    let cell = d.script(
        "const row = [...document.querySelectorAll('#table2-table tbody tr')].find(r => r.cells[0].textContent === 'positive examples');
         return row.cells[1].textContent;",
    );
    assert_eq!(cell, json!(positives["value"].to_string()));
    let per = d.script(
        "const row = [...document.querySelectorAll('#table2-table tbody tr')].find(r => r.cells[0].textContent === 'transitions per positive');
         return row.cells[1].textContent;",
    );
    let transitions = one(&f.lake, "SELECT value FROM budget WHERE run = 'mg' AND resource = 'transitions'");
    let want = transitions["value"].as_f64().unwrap() / positives["value"].as_f64().unwrap();
    assert_eq!(per, json!(format!("{want:.2}")));
    if std::env::var_os("MAGMA_REPORT_SCREENSHOTS").is_some() {
        // Tall enough for the table and the charts.
        d.call("POST", "/window/rect", Some(json!({ "width": 1500, "height": 2300 })));
        d.screenshot(&workspace_root().join("docs/report-overview.png"));
        d.call("POST", "/window/rect", Some(json!({ "width": 1500, "height": 1100 })));
    }

    // The task list leads to the tree of mg's largest task.
    let big = one(
        &f.lake,
        "SELECT task, COUNT(*) AS n FROM nodes WHERE run = 'mg' GROUP BY task ORDER BY n DESC, task LIMIT 1",
    );
    let (task, nodes) = (big["task"].as_u64().unwrap(), big["n"].as_u64().unwrap());
    assert!(nodes > 20, "{nodes}");
    d.click("#nav-tasks");
    d.wait("return document.querySelectorAll('#task-table tbody tr').length === 31", 10, "31 rows in the task list");
    d.click(&format!("#task-table tr[data-run='0'][data-task='{task}']"));
    let drawn =
        d.wait("const n = document.querySelectorAll('#tree .node').length; return n > 0 ? n : null;", 30, "tree");
    assert_eq!(drawn, json!(nodes), "the tree draws every node of the nodes table");
    let validated = d.script("return document.querySelectorAll('#tree .edge.validated').length").as_u64().unwrap();
    let selected = one(
        &f.lake,
        &format!("SELECT COUNT(*) AS n FROM selected WHERE run = 'mg' AND task = {task} AND source = 'validated'"),
    );
    assert_eq!(validated, selected["n"].as_u64().unwrap(), "every selection highlighted");

    // A node with a policy call: its chat is what the call was sent.
    let call = one(
        &f.lake,
        &format!(
            "SELECT node, cardinality(messages) AS n, messages[CAST(cardinality(messages) AS BIGINT)] AS last
             FROM model_calls WHERE run = 'mg' AND task = {task} AND role = 'policy' ORDER BY n DESC, node LIMIT 1"
        ),
    );
    let node = call["node"].as_u64().unwrap();
    let last =
        one(&f.lake, &format!("SELECT content FROM chat_messages WHERE run = 'mg' AND message = {}", call["last"]));
    d.click(&format!("#tree .node[data-id='{node}']"));
    let shown =
        d.wait("const m = document.querySelectorAll('#chat .msg'); return m.length > 0 ? m.length : null;", 10, "chat");
    assert_eq!(shown, call["n"], "the chat has the messages the policy call named");
    let first_role = d.script("return document.querySelector('#chat .msg .role').textContent");
    assert_eq!(first_role, json!("0 · system"));
    let last_shown = d.script("const m = [...document.querySelectorAll('#chat .msg')].pop(); const c = m.querySelector('.content'); return c ? c.textContent : '';");
    assert_eq!(last_shown, last["content"]);
    let state = d.script("return document.querySelector('#replayed-state').textContent");
    let r =
        run(BIN, &["replay", "state", "--lake", f.lake.to_str().unwrap(), "--run", "mg", "--node", &node.to_string()]);
    assert_eq!(r.code, 0, "{r:?}");
    assert_eq!(state.as_str().unwrap(), r.stdout, "the panel shows what `magma replay state` prints");
    if std::env::var_os("MAGMA_REPORT_SCREENSHOTS").is_some() {
        d.click("#zoom-fit");
        d.screenshot(&workspace_root().join("docs/report-tree.png"));
    }

    // The no-reexec run's labels are drawn apart from validated selections.
    d.goto(&format!("{base}#tasks"));
    let nr_task = one(&f.lake, "SELECT task FROM selected WHERE run = 'nr' AND source = 'label' ORDER BY task LIMIT 1");
    d.goto(&format!("{base}#task/2/{}", nr_task["task"]));
    d.wait("return document.querySelectorAll('#tree .ghost').length > 0", 30, "unexecuted labels drawn as ghosts");

    // Nothing was loaded from outside the report's folder, and no error logged.
    let dir = format!("file://{}/", f.report.canonicalize().unwrap().display());
    let loaded = d.requested("file://");
    assert!(loaded.iter().any(|u| u.contains("/assets/vega.min.js")), "{loaded:?}");
    assert!(loaded.iter().any(|u| u.contains("/data/r2/t")), "a task file was loaded on demand: {loaded:?}");
    for u in &loaded {
        assert!(u.starts_with(&dir), "{u} is outside the report");
    }
    let errs = errors(&d.log("browser"));
    assert!(errs.is_empty(), "console errors: {errs:?}");
    assert_eq!(d.script("return document.getElementById('error').hidden"), json!(true));
}

/// Every file of the report: (path relative to it, text).
fn report_files(root: &Path) -> Vec<(String, String)> {
    digests(root)
        .into_keys()
        .map(|rel| {
            let text = std::fs::read_to_string(root.join(&rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
            (rel, text)
        })
        .collect()
}

#[test]
fn the_report_references_nothing_outside_its_folder() {
    let f = fixture();
    let files = report_files(&f.report);
    let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
    assert!(names.contains(&"index.html") && names.contains(&"data/overview.js"), "{names:?}");
    let tasks = names.iter().filter(|n| n.starts_with("data/r")).count();
    assert_eq!(tasks, 31, "one file per task");
    let lake = f.lake.canonicalize().unwrap().display().to_string();
    let report = f.report.canonicalize().unwrap().display().to_string();
    for (name, text) in &files {
        // No absolute path of this machine, in the report's own files or its data.
        for p in [&lake, &report, &std::env::temp_dir().display().to_string()] {
            assert!(!text.contains(p.as_str()), "{name} names {p}");
        }
        if name.starts_with("assets/vega") {
            // The vendored libraries are the committed files, byte for byte
            // (their sha256 is pinned by query/assets/vendor/vendor.sh).
            let vendored = workspace_root().join("query/assets/vendor").join(name.trim_start_matches("assets/"));
            assert_eq!(text.as_bytes(), std::fs::read(&vendored).unwrap(), "{name}");
            continue;
        }
        if name.starts_with("data/") {
            // Data registers itself; the chats may quote URLs (a served
            // model's endpoint) but only as text.
            assert!(text.starts_with("MAGMA.") && text.ends_with(");\n"), "{name}");
            continue;
        }
        // The page's own files: the only URL is the SVG namespace.
        let stripped = text.replace("http://www.w3.org/2000/svg", "");
        for bad in ["http://", "https://", "//cdn", "fetch(", "XMLHttpRequest", "import(", "url("] {
            assert!(!stripped.contains(bad), "{name} contains {bad:?}");
        }
    }
    // Every src and href of the page is relative and names a file of the report.
    let (_, html) = files.iter().find(|(n, _)| n == "index.html").unwrap();
    let mut refs = 0;
    for attr in ["src=\"", "href=\""] {
        for part in html.split(attr).skip(1) {
            let target = &part[..part.find('"').unwrap()];
            if target.starts_with('#') {
                continue;
            }
            refs += 1;
            assert!(!target.contains(':') && !target.starts_with('/'), "{target}");
            assert!(f.report.join(target).is_file(), "{target} is not in the report");
        }
    }
    assert!(refs >= 7, "{refs}");
}

/// `magma report` of the fixture's four runs into `out`.
fn report_of_four_runs(lake: &str, out: &Path) -> Run {
    let out = out.to_str().unwrap();
    run(BIN, &["report", "--lake", lake, "--run", "mg", "--run", "bn", "--run", "nr", "--run", "sv", "--out", out])
}

#[test]
fn a_report_repeats_byte_for_byte_and_replaces_only_an_earlier_report() {
    let f = fixture();
    let l = f.lake.to_str().unwrap();
    let again = scratch("report", "again");
    for _ in 0..2 {
        // The second run replaces the first report in place.
        let r = report_of_four_runs(l, &again);
        assert_eq!(r.code, 0, "{r:?}");
    }
    assert_eq!(digests(&f.report), digests(&again), "two reports of one lake differ");

    // A directory that holds anything else is never overwritten.
    let other = scratch("report", "occupied");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    let r = run(BIN, &["report", "--lake", l, "--out", other.to_str().unwrap()]);
    assert_one_line_error(&r, "not a report written by `magma report`");
    assert_eq!(std::fs::read_to_string(other.join("notes.txt")).unwrap(), "mine");
}

/// `check(args, expected)`: `magma report` with `args` fails with one line
/// naming `expected`.
fn check_error(args: &[&str], expected: &str) {
    let mut all = vec!["report"];
    all.extend_from_slice(args);
    assert_one_line_error(&run(BIN, &all), expected);
}

#[test]
fn bad_input_gives_a_one_line_error_or_an_honest_empty_report() {
    let f = fixture();
    let l = f.lake.to_str().unwrap();
    let dir = scratch("report", "bad");
    let out = dir.join("out");
    let o = out.to_str().unwrap();
    check_error(&["--lake", l, "--run", "nope", "--out", o], "nope");
    check_error(&["--lake", l, "--run", "mg", "--run", "mg", "--out", o], "named twice");
    check_error(&["--lake", dir.join("missing").to_str().unwrap(), "--out", o], "missing");

    // An empty lake: a report that says there is nothing to show.
    let empty = dir.join("empty-lake");
    magma_lake::Lake::create_or_open(&empty).unwrap();
    let r = run(BIN, &["report", "--lake", empty.to_str().unwrap(), "--out", o]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("report of 0 runs, 0 tasks"), "{}", r.stdout);
    let overview = std::fs::read_to_string(out.join("data/overview.js")).unwrap();
    assert!(overview.contains(r#""runs":[]"#), "{overview}");

    // A run with no committed task yet: listed, with nothing under it.
    let lake = magma_lake::Lake::create_or_open(&dir.join("no-tasks")).unwrap();
    lake.write_run_config("idle", &json!({ "collector": "magma-gen", "seed": 1 })).unwrap();
    let r = run(BIN, &["report", "--lake", dir.join("no-tasks").to_str().unwrap(), "--run", "idle", "--out", o]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(r.stdout.contains("report of 1 runs, 0 tasks"), "{}", r.stdout);
    let tasks = std::fs::read_to_string(out.join("data/tasks.js")).unwrap();
    assert!(tasks.contains(r#""runs":["idle"]"#), "{tasks}");
}
