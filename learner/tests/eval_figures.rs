//! Evaluation, figures, the ablation and rendering as a user runs them: `skein train` on a
//! tiny team, then `skein report`, `skein eval`, `skein ablate` and `skein render`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn skein(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skein")).args(args).output().expect("skein runs")
}

fn ok(out: Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "skein failed: {err}\n{}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stdout).into_owned() + &err
}

fn tiny() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tests/tiny_team.toml").display().to_string()
}

#[path = "support/scratch.rs"]
mod scratch_dir;
use scratch_dir::Scratch;

/// A fresh path (not created), removed when the test passes.
fn scratch(name: &str) -> Scratch {
    Scratch::path("eval", name)
}

/// One trained run of the tiny team (2 iterations), shared by the tests of this file. A
/// static is never dropped, so the run has a fixed name that the next run replaces.
fn trained() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("skein-eval-shared-run");
        let _ = std::fs::remove_dir_all(&dir);
        ok(skein(&["train", "--config", &tiny(), "--workers", "0", "--run-dir", dir.to_str().unwrap()]));
        dir
    })
}

/// A PNG that decodes to `size` and is not blank; its SVG twin parses as SVG.
fn check_figure(stem: &Path, size: (u32, u32)) {
    let png = PathBuf::from(format!("{}.png", stem.display()));
    let img = image::open(&png).unwrap_or_else(|e| panic!("{} does not decode: {e}", png.display())).to_rgb8();
    assert_eq!(img.dimensions(), size, "{}", png.display());
    let lum: Vec<f64> = img.pixels().map(|p| (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0).collect();
    let m = lum.iter().sum::<f64>() / lum.len() as f64;
    let var = lum.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / lum.len() as f64;
    assert!(var > 50.0, "{} looks blank (luminance variance {var})", png.display());
    let svg = PathBuf::from(format!("{}.svg", stem.display()));
    let text = std::fs::read_to_string(&svg).unwrap_or_else(|e| panic!("{}: {e}", svg.display()));
    let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{} does not parse: {e}", svg.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg", "{}", svg.display());
    assert!(doc.descendants().filter(|n| n.is_element()).count() > 20, "{} is nearly empty", svg.display());
}

#[test]
fn training_and_evaluation_figures_exist_decode_and_are_not_blank() {
    let run = trained();
    let r = run.to_str().unwrap();
    ok(skein(&["report", r]));
    ok(skein(&["eval", r, "--episodes", "20", "--steps", "50", "--name", "figs"]));
    let f = run.join("figures");
    for (stem, size) in [
        ("training-reward", (640, 420)),
        ("training-entropy", (640, 420)),
        ("training-losses", (1280, 420)),
        ("training-kl-clip", (1280, 420)),
        ("training-frames-per-s", (640, 420)),
        ("eval-figs-targets", (640, 420)),
        ("eval-figs-pmf", (640, 420)),
        ("eval-figs-discovery", (640, 420)),
        ("eval-figs-safety", (640, 420)),
    ] {
        check_figure(&f.join(stem), size);
    }
    // The results directory holds the metrics and every CSV.
    let e = run.join("eval/figs");
    for file in [
        "metrics.json",
        "targets_over_time.csv",
        "final_targets_pmf.csv",
        "discovery.csv",
        "agents.csv",
        "episodes.csv",
    ] {
        assert!(e.join(file).is_file(), "no {file}");
    }
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(e.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["iteration"], 2);
    assert_eq!(m["targets_mean"].as_array().unwrap().len(), 50);
    assert_eq!(std::fs::read_to_string(e.join("episodes.csv")).unwrap().lines().count(), 21);
    // The same name again replaces the set whole, leaving nothing beside it.
    ok(skein(&["eval", r, "--episodes", "5", "--steps", "50", "--name", "figs"]));
    assert_eq!(std::fs::read_to_string(e.join("episodes.csv")).unwrap().lines().count(), 6);
    let mut evals: Vec<String> = std::fs::read_dir(run.join("eval"))
        .unwrap()
        .map(|d| d.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    evals.sort();
    assert!(evals.iter().all(|n| !n.starts_with('.')), "left beside the evaluations: {evals:?}");
    // A default name holds the checkpoint's iteration, a protocol other than 200 x 100
    // and the --set, dots and all: four figures, none cut at a dot.
    ok(skein(&["eval", r, "--episodes", "4", "--steps", "20", "--set", "env.safety.filter=off"]));
    let name = "trained-it00000002-seed1000003-4x20-env.safety.filter=off";
    assert!(run.join("eval").join(name).join("metrics.json").is_file(), "no eval/{name}");
    for kind in ["targets", "pmf", "discovery", "safety"] {
        check_figure(&f.join(format!("eval-{name}-{kind}")), (640, 420));
    }
    assert!(
        !f.join("eval-trained-it00000002-seed1000003-4x20-env.safety.png").exists(),
        "a figure name was cut at a dot"
    );
}

#[test]
fn a_trained_evaluation_splits_its_entropy_into_parts_that_match_the_training_log() {
    let run = trained();
    let r = run.to_str().unwrap();
    ok(skein(&["eval", r, "--episodes", "20", "--steps", "50", "--name", "entropy"]));
    let dir = run.join("eval/entropy");
    let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    let (parts, metrics) = (read(&dir.join("entropy.json")), read(&dir.join("metrics.json")));
    let last = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let logged: serde_json::Value = serde_json::from_str(last.lines().last().unwrap()).unwrap();
    // Every agent-step of a running episode counts once per agent of the type (the tiny
    // team: 2 holonomic, 1 diff drive).
    let agent_steps = (metrics["episode_length_mean"].as_f64().unwrap() * 20.0).round() as u64;
    let parts = parts.as_array().expect("one entry per agent type");
    assert_eq!(parts.len(), 2);
    for (p, (kind, agents)) in parts.iter().zip([("holonomic", 2), ("diff_drive", 1)]) {
        assert_eq!(p["kind"], kind);
        let f = |group: &str, key: &str| p[group][key].as_f64().unwrap_or_else(|| panic!("{kind} {group}.{key}"));
        assert_eq!(p["all"]["samples"].as_u64(), Some(agent_steps * agents), "{kind}");
        assert_eq!((p["movement"]["dims"].as_u64(), p["message"]["dims"].as_u64()), (Some(2), Some(16)));
        for group in ["movement", "message", "all"] {
            assert!(f(group, "tanh_jacobian") <= 0.0, "{kind} {group}: the Jacobian's term is never positive");
            assert!((f(group, "total") - f(group, "gaussian") - f(group, "tanh_jacobian")).abs() < 1e-9);
        }
        assert!((f("movement", "total") + f("message", "total") - f("all", "total")).abs() < 1e-6, "{kind}");
        // Two iterations (8 Adam steps) in, the policy is nearly its initial one, whose
        // entropy training logged (a Monte-Carlo estimate on its own states): the parts
        // add up to it.
        let trained = logged[format!("entropy_{kind}")].as_f64().unwrap();
        assert!(
            (f("all", "total") - trained).abs() < 0.5,
            "{kind}: {} against the logged {trained}",
            f("all", "total")
        );
    }
    // Episodes that end early (one target in a small arena) count their steps only.
    let early = ["--set", "env.arena_size=6.0", "--set", "env.targets.n_targets=1"];
    ok(skein(&[&["eval", r, "--episodes", "20", "--steps", "50", "--name", "early"][..], &early[..]].concat()));
    let (parts, metrics) = (read(&run.join("eval/early/entropy.json")), read(&run.join("eval/early/metrics.json")));
    assert!(metrics["terminated_fraction"].as_f64().unwrap() > 0.0, "no episode ended early: {metrics}");
    let agent_steps = (metrics["episode_length_mean"].as_f64().unwrap() * 20.0).round() as u64;
    assert!(agent_steps < 20 * 50);
    assert_eq!(parts[0]["all"]["samples"].as_u64(), Some(2 * agent_steps), "{parts}");
    assert_eq!(parts[1]["all"]["samples"].as_u64(), Some(agent_steps), "{parts}");
    // A baseline has no distribution to split.
    ok(skein(&["eval", r, "--policy", "greedy", "--episodes", "4", "--steps", "20", "--name", "greedy"]));
    assert!(run.join("eval/greedy/metrics.json").is_file());
    assert!(!run.join("eval/greedy/entropy.json").exists(), "a greedy evaluation wrote entropy.json");
}

#[test]
fn without_a_filter_the_policy_collides_with_braking_never_and_paper_is_reported() {
    let run = trained().to_str().unwrap();
    let eval = |filter: &str| -> serde_json::Value {
        let out = skein(&[
            "eval",
            run,
            "--json",
            "--name",
            &format!("filter-{filter}"),
            "--set",
            "env.arena_size=6.0",
            "--set",
            &format!("env.safety.filter=\"{filter}\""),
        ]);
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_str(&stdout).unwrap()
    };
    let (off, braking, paper) = (eval("off"), eval("braking"), eval("paper"));
    assert_eq!(off["filter"], "off");
    assert!(off["collisions_mean"].as_f64().unwrap() > 0.0, "no collision without a filter: {off}");
    assert_eq!(braking["collisions_mean"].as_f64().unwrap(), 0.0, "braking let agents collide");
    assert!(braking["interventions_mean"].as_f64().unwrap() > 0.0);
    assert!(paper["collisions_mean"].as_f64().is_some() && paper["filter"] == "paper");
}

#[test]
fn ablate_produces_every_output_and_reuses_its_runs() {
    let out = scratch("ablate");
    let o = out.to_str().unwrap();
    let args = [
        "ablate",
        "--config",
        &tiny(),
        "--schemes",
        "R1,R2",
        "--iterations",
        "2",
        "--workers",
        "0",
        "--out",
        o,
        "--episodes",
        "20",
        "--steps",
        "40",
    ];
    let first = ok(skein(&args));
    assert!(first.contains("R1: training") && first.contains("R2: training"), "{first}");
    for s in ["R1", "R2"] {
        assert!(out.join(s).join("checkpoints").is_dir() && out.join(s).join("eval/ablation/metrics.json").is_file());
    }
    check_figure(&out.join("figures/fig2-episode-reward"), (1920, 420));
    check_figure(&out.join("figures/fig3-entropy-targets-pmf"), (1280, 840));
    check_figure(&out.join("figures/fig3b-targets-over-time"), (640, 420));
    check_figure(&out.join("figures/fig4-agent-discovery"), (1280, 420));
    // Every panel its own letter; the iteration and step axes take integer ticks.
    for (fig, letters) in
        [("fig2-episode-reward", "abc"), ("fig3-entropy-targets-pmf", "abcd"), ("fig4-agent-discovery", "ab")]
    {
        let svg = std::fs::read_to_string(out.join(format!("figures/{fig}.svg"))).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let texts: Vec<&str> =
            doc.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).map(str::trim).collect();
        for l in letters.chars() {
            let n = texts.iter().filter(|t| t.starts_with(&format!("({l})"))).count();
            assert_eq!(n, 1, "{fig}: {n} panels titled ({l}): {texts:?}");
        }
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for row in ["| R1 |", "| R2 |", "| random |", "| greedy |"] {
        assert!(summary.contains(row), "summary.md lacks {row}:\n{summary}");
    }
    let metrics = std::fs::read_to_string(out.join("R1/metrics.csv")).unwrap();
    let second = ok(skein(&args));
    assert!(second.contains("R1: reusing") && second.contains("R2: reusing"), "{second}");
    assert!(!second.contains("skein train"), "the second call trained again: {second}");
    assert_eq!(std::fs::read_to_string(out.join("R1/metrics.csv")).unwrap(), metrics);
    // Runs of another config are refused, naming the key; a key of how a run computes is
    // not another experiment.
    let with = |set: &'static str| [&args[..], &["--set", set]].concat();
    let other = skein(&with("train.seed=7"));
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success() && err.contains("train.seed: 0 in the run, 7 here"), "{err}");
    let threads = ok(skein(&with("train.learner_threads=1")));
    assert!(threads.contains("R1: reusing") && threads.contains("train.learner_threads"), "{threads}");
    assert_eq!(std::fs::read_to_string(out.join("R1/metrics.csv")).unwrap(), metrics);
    // A directory of another scheme is refused, not overwritten.
    let bad =
        skein(&["ablate", "--config", &tiny(), "--schemes", "R3", "--iterations", "2", "--workers", "0", "--out", o]);
    assert!(bad.status.success(), "{}", String::from_utf8_lossy(&bad.stderr));
    std::fs::rename(out.join("R1"), out.join("R4")).unwrap();
    let refused =
        skein(&["ablate", "--config", &tiny(), "--schemes", "R4", "--iterations", "2", "--workers", "0", "--out", o]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("holds a run of scheme R1, not R4"));
}

#[test]
fn render_writes_an_animated_gif_and_an_svg_of_the_episode() {
    let run = trained().to_str().unwrap();
    let dir = scratch("render");
    std::fs::create_dir_all(&dir).unwrap();
    let gif = dir.join("episode.gif");
    ok(skein(&["render", run, "--steps", "30", "--out", gif.to_str().unwrap(), "--size", "320"]));
    let file = std::io::BufReader::new(std::fs::File::open(&gif).unwrap());
    let frames = image::AnimationDecoder::into_frames(image::codecs::gif::GifDecoder::new(file).unwrap())
        .collect_frames()
        .unwrap();
    assert!((2..=31).contains(&frames.len()), "{} frames", frames.len());
    assert_eq!(frames[0].buffer().dimensions(), (320, 320));
    let svg = dir.join("episode.svg");
    ok(skein(&["render", run, "--steps", "30", "--out", svg.to_str().unwrap()]));
    let text = std::fs::read_to_string(&svg).unwrap();
    let doc = roxmltree::Document::parse(&text).unwrap();
    assert!(doc.descendants().any(|n| n.has_tag_name("circle")), "no agents or targets drawn");
    let bad = skein(&["render", run, "--out", dir.join("episode.bmp").to_str().unwrap()]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("expected a .gif, .svg or .png"));
    let bad = skein(&["render", run, "--size", "0", "--out", gif.to_str().unwrap()]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--size 0: expected 64 to 4096"));
}

#[test]
fn eval_refuses_a_path_that_is_no_run_and_trained_without_one() {
    let nothing = scratch("nothing");
    std::fs::create_dir_all(&nothing).unwrap();
    let out = skein(&["eval", nothing.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("is neither a run directory"));
    let out = skein(&["eval"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("needs a run directory"));
}

/// With R4 among the schemes, the ablation also evaluates R4's policy under the braking
/// filter (no collision, by the filter's invariant) and with no filter, and takes in an
/// `R4-braking` run trained next to it; all on the same scenes.
#[test]
fn ablate_evaluates_r4_under_the_other_filters_and_an_r4_braking_run() {
    let out = scratch("ablate-r4");
    let o = out.to_str().unwrap();
    let braking = out.join("R4-braking");
    ok(skein(&[
        "train",
        "--config",
        &tiny(),
        "--set",
        "env.reward.scheme=\"R4\"",
        "--set",
        "env.safety.filter=\"braking\"",
        "--iterations",
        "2",
        "--workers",
        "0",
        "--run-dir",
        braking.to_str().unwrap(),
    ]));
    let args = ["ablate", "--config", &tiny(), "--schemes", "R4", "--iterations", "2", "--workers", "0", "--out", o];
    ok(skein(&[&args[..], &["--episodes", "30", "--steps", "40"]].concat()));
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for row in ["| R4 |", "| R4, braking filter |", "| R4, no filter |", "| R4-braking |", "| random |"] {
        assert!(summary.contains(row), "summary.md lacks {row}:\n{summary}");
    }
    let metrics = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    };
    let under_braking = metrics(&out.join("R4/eval/ablation-filter-braking"));
    assert_eq!(under_braking["filter"], "braking");
    assert_eq!(under_braking["collisions_mean"].as_f64(), Some(0.0), "{under_braking}");
    assert_eq!(metrics(&out.join("R4/eval/ablation-filter-off"))["filter"], "off");
    assert_eq!(metrics(&braking.join("eval/ablation"))["filter"], "braking");
}

/// An axis of counts (iterations, steps) takes integer tick labels ("100", not "100.0");
/// a fractional axis keeps its decimals.
#[test]
fn count_axes_take_integer_ticks() {
    use learner::plots::figures::{LinePanel, Panel, Series, draw};
    let dir = scratch("ticks");
    std::fs::create_dir_all(&*dir).unwrap();
    let points: Vec<(f64, f64)> = (0..=834).map(|i| (i as f64, (i as f64 / 834.0).sqrt())).collect();
    let series = vec![Series { name: "R1".into(), color: plotters::style::RGBColor(0, 0, 200), points, band: None }];
    let panel = Panel::Line(LinePanel {
        title: "(a) t".into(),
        x_label: "iteration".into(),
        y_label: "v".into(),
        series,
        ranges: None,
    });
    draw(&dir.join("ticks"), &[panel], 1).unwrap();
    let svg = std::fs::read_to_string(dir.join("ticks.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let texts: Vec<&str> = doc.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).map(str::trim).collect();
    assert!(
        texts.contains(&"800")
            && !texts.iter().any(|t| t.ends_with(".0") && t.parse::<f64>().is_ok_and(|v| v >= 100.0)),
        "{texts:?}"
    );
    assert!(texts.iter().any(|t| *t == "0.5" || *t == "0.50"), "the fractional axis keeps decimals: {texts:?}");
}

/// The text nodes of an SVG figure.
fn svg_texts(stem: &Path) -> Vec<String> {
    let svg = std::fs::read_to_string(format!("{}.svg", stem.display())).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    doc.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).map(|t| t.trim().to_string()).collect()
}

/// `skein ablate --beside OTHER`: every panel of Figs. 2-4 beside the other ablation's, the
/// pair captioned with each setup, read from the other's files (not evaluated again); a
/// `--beside` that is no folder is refused before anything trains.
#[test]
fn ablate_beside_draws_each_panel_next_to_the_other_setups() {
    let (printed, vmas) = (scratch("beside-printed"), scratch("beside-vmas"));
    let common = ["--config", &tiny(), "--schemes", "R1,R2", "--iterations", "2", "--workers", "0"];
    let small = ["--episodes", "20", "--steps", "40"];
    ok(skein(&[&["ablate"], &common[..], &small, &["--out", printed.to_str().unwrap()]].concat()));
    let before = std::fs::read(printed.join("R1/eval/ablation/metrics.json")).unwrap();
    let args = [
        &["ablate"],
        &common[..],
        &small,
        &["--set", "env.dynamics=\"vmas\"", "--out", vmas.to_str().unwrap(), "--beside", printed.to_str().unwrap()],
    ]
    .concat();
    ok(skein(&args));
    assert_eq!(std::fs::read(printed.join("R1/eval/ablation/metrics.json")).unwrap(), before, "--beside wrote there");
    let name = printed.file_name().unwrap().to_string_lossy().into_owned();
    let dir = vmas.join(format!("figures/beside-{name}"));
    // Two columns, one row per panel of the figure alone.
    for (fig, rows) in [
        ("fig2-episode-reward", 3),
        ("fig3-entropy-targets-pmf", 4),
        ("fig3b-targets-over-time", 1),
        ("fig4-agent-discovery", 2),
    ] {
        let stem = dir.join(format!("{fig}-beside"));
        check_figure(&stem, (1280, 420 * rows));
        let texts = svg_texts(&stem);
        for k in 0..2 * rows {
            let letter = char::from(b'a' + k as u8);
            let titles: Vec<&String> = texts.iter().filter(|t| t.starts_with(&format!("({letter})"))).collect();
            assert_eq!(titles.len(), 1, "{fig}: panels titled ({letter}): {texts:?}");
            let setup = if k % 2 == 0 { "printed dynamics)" } else { "VMAS dynamics)" };
            assert!(
                titles[0].ends_with(setup),
                "{fig}: panel ({letter}) is {:?}, expected its setup {setup:?}",
                titles[0]
            );
        }
    }
    let missing = scratch("beside-missing");
    let out = skein(
        &[&["ablate"], &common[..], &["--out", missing.to_str().unwrap(), "--beside", "/nonexistent/x"]].concat(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--beside /nonexistent/x: not a folder"), "{err}");
    assert!(!missing.join("R1").exists(), "it trained before refusing --beside");
}

/// Panels put on one scale share their axes: the union of their data, whatever each
/// holds; bars share their top.
#[test]
fn shared_axes_cover_every_panel_of_the_pair() {
    use learner::plots::figures::{BarPanel, LinePanel, Panel, Series, share_axes};
    let c = plotters::style::RGBColor(0, 0, 200);
    let line = |pts: Vec<(f64, f64)>| {
        Panel::Line(LinePanel {
            series: vec![Series { name: "s".into(), color: c, points: pts, band: None }],
            ..LinePanel::default()
        })
    };
    let bar = |v: Vec<f64>| {
        Panel::Bar(BarPanel {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            categories: vec!["0".into(), "1".into()],
            groups: vec![("g".into(), c, v)],
            y_top: None,
        })
    };
    let mut lines = [line(vec![(0.0, -1.0), (10.0, 2.0)]), line(vec![(0.0, 5.0), (20.0, 6.0)])];
    share_axes(&mut lines);
    let ranges: Vec<_> =
        lines.iter().map(|p| if let Panel::Line(l) = p { l.ranges.clone().unwrap() } else { unreachable!() }).collect();
    assert_eq!(ranges[0], ranges[1]);
    let (x, y) = &ranges[0];
    assert!(x.start <= 0.0 && x.end >= 20.0 && y.start <= -1.0 && y.end >= 6.0, "{ranges:?}");
    let mut bars = [bar(vec![0.2, 0.3]), bar(vec![0.1, 0.8])];
    share_axes(&mut bars);
    for b in &bars {
        let Panel::Bar(b) = b else { unreachable!() };
        assert!(b.y_top.is_some_and(|t| (t - 0.88).abs() < 1e-12), "{:?}", b.y_top);
    }
}
