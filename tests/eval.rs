//! `dlo-servo eval` end to end at CI size: tiny policies of every kind trained from a short
//! collected episode, one trial per policy and execution scheme on one cell, every table
//! written; a resume that runs nothing again; shards merged into the whole; checkpoints of the
//! wrong kind and missing ones refused by name; the same policies on the real clock.

mod common;

use std::ffi::OsString;
use std::path::Path;

use common::{dlo_servo, dlo_servo_ok as run_ok, tiny_sim_config};

fn run_err(args: &[OsString]) -> String {
    let out = dlo_servo().args(args).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{args:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn os(s: &str) -> OsString {
    OsString::from(s)
}

fn path(p: &Path) -> OsString {
    p.as_os_str().to_os_string()
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p.join("trials.jsonl"))
        .unwrap()
        .lines()
        .count()
}

fn train(data: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        os("train"),
        os("policy"),
        os("--size"),
        os("tiny"),
        os("--epochs"),
        os("1"),
        os("--include-failed"),
        os("--rerun"),
        os("none"),
        os("--data"),
        path(data),
        os("--out"),
        path(out),
    ];
    args.extend(extra.iter().map(|s| os(s)));
    run_ok(&args);
}

#[test]
fn an_evaluation_of_every_policy_kind_writes_every_table_resumes_and_merges_its_shards() {
    let config = tiny_sim_config("eval", 0);
    let root = config.parent().unwrap().to_path_buf();
    let data = root.join("data");
    let _ = std::fs::remove_dir_all(&data);
    run_ok(&[
        os("collect"),
        os("--task"),
        os("C"),
        os("--material"),
        os("cotton"),
        os("--episodes"),
        os("1"),
        os("--fps"),
        os("10"),
        os("--image-size"),
        os("32x24"),
        os("--time-limit"),
        os("3"),
        os("--keep-failed"),
        os("--out"),
        path(&data),
    ]);
    let oracle = root.join("oracle");
    let task_only = root.join("task-only");
    let specialists = root.join("specialists");
    train(&data, &oracle, &[]);
    train(&data, &task_only, &["--conditioning", "task"]);
    train(
        &data,
        &specialists.join("C_cotton"),
        &[
            "--conditioning",
            "none",
            "--only-task",
            "C",
            "--only-material",
            "cotton",
        ],
    );
    let estimator = root.join("estimator");
    run_ok(&[
        os("train"),
        os("estimator"),
        os("--size"),
        os("tiny"),
        os("--epochs"),
        os("1"),
        os("--rerun"),
        os("none"),
        os("--data"),
        path(&data),
        os("--out"),
        path(&estimator),
    ]);
    let out = root.join("eval");
    let _ = std::fs::remove_dir_all(&out);
    let eval_args = |out: &Path, extra: &[&str]| -> Vec<OsString> {
        let mut a = vec![
            os("eval"),
            os("--policies"),
            os("expert,specialist,task-only,oracle,estimated"),
            os("--tasks"),
            os("C"),
            os("--materials"),
            os("cotton"),
            os("--trials"),
            os("1"),
            os("--time-limit"),
            os("3"),
            os("--specialist"),
            path(&specialists),
            os("--task-only"),
            path(&task_only),
            os("--oracle"),
            path(&oracle),
            os("--estimator"),
            path(&estimator),
            os("--table-estimator"),
            os(&format!("small={}", estimator.display())),
            os("--config"),
            path(&config),
            os("--out"),
            path(out),
        ];
        a.extend(extra.iter().map(|s| os(s)));
        a
    };
    let stdout = run_ok(&eval_args(&out, &[]));
    // Two schemes × five policies × one cell × one trial.
    assert_eq!(lines(&out), 10, "{stdout}");
    for want in [
        "## Execution `paper`",
        "## Execution `async`",
        "### Success per material (Table II)",
        "### Success per cell",
        "### The estimator over the episode",
        "### p(true material), successful against failed trials",
        "### Estimators on the Oracle's rollouts (Table I)",
        "| *the paper's average* | — | 41.7 % | 45.8 % | 60.0 % | 60.8 % |",
        "| C | cotton | ",
    ] {
        assert!(stdout.contains(want), "missing {want:?} in\n{stdout}");
    }
    for png in ["table2_paper.png", "table2_async.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("10 trials of 10 asked"), "{md}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(json["trials"], 10);
    let paper = &json["executions"][0];
    assert_eq!(paper["execution"], "paper");
    // Table II: cotton, then the average; a rate per policy, each out of one trial.
    assert_eq!(paper["by_material"].as_array().unwrap().len(), 2);
    for rate in paper["by_material"][1]["rates"].as_array().unwrap() {
        assert_eq!(rate["trials"], 1, "{rate}");
        assert!(rate["low"].as_f64().unwrap() <= rate["rate"].as_f64().unwrap());
    }
    // The estimator ran in the Oracle's and the Estimated policy's trials.
    let est: Vec<&str> = paper["estimator"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    assert_eq!(est, vec!["oracle", "estimated"]);
    assert!(paper["estimator"][1]["observations"].as_u64().unwrap() > 0);
    // Table I: the same weights watching the Oracle's frames beside the worker's own estimator
    // score exactly what it scores.
    let table = paper["estimator_table"].as_array().unwrap();
    assert_eq!(table.len(), 2, "{table:?}");
    assert_eq!(table[0]["name"], "estimator");
    assert_eq!(table[1]["name"], "small");
    assert!(table[0]["observations"].as_u64().unwrap() > 0);
    assert_eq!(table[0]["observations"], table[1]["observations"]);
    assert_eq!(table[0]["accuracy"], table[1]["accuracy"]);
    assert_eq!(table[0]["fifths"], table[1]["fifths"]);
    assert_eq!(table[1]["paper"], 0.9626);
    // Every trial record names its cell and seed; the expert's carries no estimator.
    let first: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(out.join("trials.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(first["policy"], "expert");
    // A policy tries at most one chunk per observation (0.1 s at 10 fps), also when the
    // worker's checks refuse its chunks: lock-step does not let it replan every period.
    for line in std::fs::read_to_string(out.join("trials.jsonl"))
        .unwrap()
        .lines()
    {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        if r["policy"] == "expert" {
            continue;
        }
        let tries = r["chunks"].as_u64().unwrap() + r["chunks_refused"].as_u64().unwrap();
        let limit = (r["sim_time"].as_f64().unwrap() / 0.1).ceil() as u64 + 2;
        assert!(tries <= limit, "{tries} tries in {} s: {r}", r["sim_time"]);
    }
    assert_eq!(first["seed"], 0);
    assert!(first["estimator"].is_null());
    // Policy trials carry their chunk boundaries where the servo took two or more chunks.
    for line in std::fs::read_to_string(out.join("trials.jsonl"))
        .unwrap()
        .lines()
    {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        let accepted = r["chunks"].as_u64().unwrap();
        let n = r["boundaries"].as_array().map_or(0, |b| b.len()) as u64;
        assert!(
            n < accepted.max(1),
            "{n} boundaries of {accepted} chunks: {r}"
        );
        for b in r["boundaries"].as_array().into_iter().flatten() {
            assert!(b["jump_mm_per_step"].as_f64().unwrap() >= 0.0, "{b}");
        }
    }

    // The same evaluation again, into another directory: the same trials, record for record
    // (the wall time aside). In lock-step the worker plans with no inference latency, so
    // neither the machine's speed nor its load changes a rollout.
    let repeat = root.join("eval-repeat");
    let _ = std::fs::remove_dir_all(&repeat);
    run_ok(&eval_args(&repeat, &[]));
    let records = |dir: &Path| -> Vec<String> {
        let mut all: Vec<String> = std::fs::read_to_string(dir.join("trials.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let mut r: serde_json::Value = serde_json::from_str(l).unwrap();
                r.as_object_mut().unwrap().remove("wall_s");
                r.to_string()
            })
            .collect();
        // Trials run in parallel finish in any order.
        all.sort();
        all
    };
    assert_eq!(records(&out), records(&repeat));

    // Resumed with the same settings: nothing runs again.
    let again = run_ok(&eval_args(&out, &[]));
    assert!(again.contains("10 done before, 0 to run"), "{again}");
    assert_eq!(lines(&out), 10);
    // Other settings into the same directory are refused by name.
    let e = run_err(&eval_args(&out, &["--seed", "5"]));
    assert!(e.contains("seed 0 there, 5 asked"), "{e}");

    // Two shards of the expert's trials, merged: the same trials as one run.
    let shard_args = |out: &Path, shard: &str| -> Vec<OsString> {
        vec![
            os("eval"),
            os("--policies"),
            os("expert"),
            os("--tasks"),
            os("C,SV"),
            os("--materials"),
            os("cotton"),
            os("--trials"),
            os("2"),
            os("--execution"),
            os("paper"),
            os("--time-limit"),
            os("2"),
            os("--config"),
            path(&config),
            os("--shard"),
            os(shard),
            os("--out"),
            path(out),
        ]
    };
    let (s1, s2, merged) = (root.join("s1"), root.join("s2"), root.join("merged"));
    for d in [&s1, &s2, &merged] {
        let _ = std::fs::remove_dir_all(d);
    }
    run_ok(&shard_args(&s1, "1/2"));
    run_ok(&shard_args(&s2, "2/2"));
    assert_eq!((lines(&s1), lines(&s2)), (2, 2));
    let stdout = run_ok(&[
        os("eval"),
        os("merge"),
        path(&s1),
        path(&s2),
        os("--out"),
        path(&merged),
    ]);
    assert_eq!(lines(&merged), 4);
    assert!(stdout.contains("4 trials of 4 asked"), "{stdout}");
    // A shard of another evaluation does not merge.
    let e = run_err(&[
        os("eval"),
        os("merge"),
        path(&s1),
        path(&out),
        os("--out"),
        path(&root.join("m2")),
    ]);
    assert!(
        e.contains("neither a shard of one evaluation nor other policies"),
        "{e}"
    );

    // `--record`: one recording per trial, expert and policy alike, that `inspect` reads: every
    // tick of the trial (2 s at 500 Hz), the policy's chunks accepted or refused by the servo.
    let rec = root.join("rec");
    let _ = std::fs::remove_dir_all(&rec);
    run_ok(&[
        os("eval"),
        os("--policies"),
        os("expert,oracle"),
        os("--oracle"),
        path(&oracle),
        os("--tasks"),
        os("C"),
        os("--materials"),
        os("cotton"),
        os("--trials"),
        os("1"),
        os("--execution"),
        os("paper"),
        os("--time-limit"),
        os("2"),
        os("--config"),
        path(&config),
        os("--record"),
        path(&rec),
        os("--out"),
        path(&root.join("recorded")),
    ]);
    for policy in ["expert", "oracle"] {
        let rrd = rec.join(format!("paper_{policy}_C_cotton_trial-0.rrd"));
        assert!(rrd.exists(), "{}", rrd.display());
        let report = common::inspect_json(&["--no-pca-out"], &rrd);
        let run = &report["runs"][0];
        let ticks = run["ticks"].as_u64().unwrap();
        assert!((990..=1010).contains(&ticks), "{policy}: {run:#}");
        assert_eq!(
            run["faults"].as_array().unwrap().len(),
            0,
            "{policy}: {run:#}"
        );
    }

    // A checkpoint of the wrong kind, and a missing one, are named with the fix.
    let e = run_err(&[
        os("eval"),
        os("--policies"),
        os("oracle"),
        os("--oracle"),
        path(&task_only),
        os("--out"),
        path(&root.join("bad")),
    ]);
    assert!(e.contains("conditioned on task only"), "{e}");
    assert!(e.contains("--conditioning task+material"), "{e}");
    let e = run_err(&[
        os("eval"),
        os("--policies"),
        os("specialist"),
        os("--tasks"),
        os("SV"),
        os("--specialist"),
        path(&specialists),
        os("--out"),
        path(&root.join("bad")),
    ]);
    assert!(
        e.contains("no ") && e.contains("SV_silicone") && e.contains("--only-task SV"),
        "{e}"
    );
    let e = run_err(&[
        os("eval"),
        os("--policies"),
        os("estimated"),
        os("--oracle"),
        path(&oracle),
        os("--out"),
        path(&root.join("bad")),
    ]);
    assert!(e.contains("needs --estimator"), "{e}");

    // The real clock: the same policies through `run`'s loop (the simulated UR5e over RTDE on
    // its own 500 Hz clock, the worker on its thread), one trial at a time.
    let real_config = tiny_sim_config("eval-real", 1780);
    let real = root.join("real");
    let _ = std::fs::remove_dir_all(&real);
    let real_args = |extra: &[&str]| -> Vec<OsString> {
        let mut a = vec![
            os("eval"),
            os("--clock"),
            os("real"),
            os("--policies"),
            os("oracle,estimated"),
            os("--execution"),
            os("paper,async"),
            os("--tasks"),
            os("C"),
            os("--materials"),
            os("cotton"),
            os("--trials"),
            os("1"),
            os("--time-limit"),
            os("2"),
            os("--oracle"),
            path(&oracle),
            os("--estimator"),
            path(&estimator),
            os("--config"),
            path(&real_config),
            os("--out"),
            path(&real),
        ];
        a.extend(extra.iter().map(|s| os(s)));
        a
    };
    let stdout = run_ok(&real_args(&[]));
    assert_eq!(lines(&real), 4, "{stdout}");
    assert!(stdout.contains("real clock"), "{stdout}");
    assert!(stdout.contains("### Pace on the real clock"), "{stdout}");
    for line in std::fs::read_to_string(real.join("trials.jsonl"))
        .unwrap()
        .lines()
    {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        // Robot time passes as wall time does: the trial lasted its 2 s (plus the bring-up),
        // never faster than the robot's clock as a lock-step trial runs.
        let (robot, wall) = (
            r["sim_time"].as_f64().unwrap(),
            r["wall_s"].as_f64().unwrap(),
        );
        assert!((1.8..=2.3).contains(&robot), "{r}");
        assert!(wall >= robot, "{r}");
        // A one-epoch policy's chunks are noise, mostly refused by the worker's checks: the
        // servo holds, and the pace says so; chunks it took come with their latency.
        let pace = &r["pace"];
        let idle = pace["idle_share"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&idle), "{r}");
        if r["chunks"].as_u64().unwrap() == 0 {
            assert_eq!(idle, 1.0, "{r}");
        } else {
            assert!(pace["latency_p50_ms"].as_f64().unwrap() > 0.0, "{r}");
        }
        assert!(
            r["chunks"].as_u64().unwrap() + r["chunks_refused"].as_u64().unwrap() > 0,
            "{r}"
        );
        // The estimator ran beside the Oracle and conditioned the Estimated policy.
        assert!(
            r["estimator"]["fifths"][0]["n"].as_u64().unwrap() > 0,
            "{r}"
        );
        // Boundaries as in lock-step: at most one per accepted chunk after the first (these
        // noisy chunks are all refused; the supervisor's log itself is tested on a lock-step
        // episode's telemetry drained through the logger's rings).
        let accepted = r["chunks"].as_u64().unwrap();
        let n = r["boundaries"].as_array().map_or(0, |b| b.len());
        assert!(
            (n as u64) < accepted.max(1),
            "{n} boundaries of {accepted} chunks: {r}"
        );
    }
    let e = run_err(&real_args(&["--jobs", "2"]));
    assert!(e.contains("one at a time") && e.contains("--shard"), "{e}");
    let e = run_err(&[
        os("eval"),
        os("--clock"),
        os("real"),
        os("--policies"),
        os("expert"),
        os("--out"),
        path(&root.join("bad")),
    ]);
    assert!(e.contains("lock-step only"), "{e}");
    // The same directory on the other clock is another evaluation.
    let mut lockstep_args = real_args(&[]);
    lockstep_args[2] = os("lockstep");
    let e = run_err(&lockstep_args);
    assert!(e.contains("clock real there, lockstep asked"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}
