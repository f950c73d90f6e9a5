//! `skein render`: one evaluation episode drawn frame by frame: the arena, agents by type
//! (diff-drive with its heading), lidar rays, communication edges within r_c, the safety
//! sets each agent's filter keeps around its neighbours, targets (acquired ones faded)
//! and a clock with the targets count. `.gif` animates it; `.svg` and `.png` draw the
//! whole episode at once (trajectories, and the last frame's state).

use crate::eval::{PolicyChoice, load_policy};
use crate::plots::figures::{DIFF_DRIVE_COLOR, HOLONOMIC_COLORS};
use actor::eval::{EvalPolicy, EvalSpec, evaluate_with};
use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use shared::config::Config;
use sim::safety_filter::{CollisionSet, FilterParams, stopping_distance};
use sim::{AgentKind, AgentState, FilterKind, Target, Vec2};
use std::path::{Path, PathBuf};

/// Options of `skein render`.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// A run directory (its newest checkpoint) or a checkpoint; optional for
    /// `--policy random|greedy`.
    pub target: Option<PathBuf>,
    /// Seed of the episode's env (default: the evaluation seed, 1000003 + train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Output file: `.gif` (animated), or `.svg` / `.png` (the whole episode in one
    /// picture: trajectories and the last frame).
    #[arg(long)]
    pub out: PathBuf,
    /// Who acts.
    #[arg(long, value_enum, default_value = "trained")]
    pub policy: PolicyChoice,
    /// Steps at most (default: env.max_steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Override a config field, e.g. --set env.safety.filter=braking.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Config of the env when no run is given.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Picture size in pixels (square).
    #[arg(long, default_value_t = 480)]
    pub size: u32,
    /// GIF frame delay, ms.
    #[arg(long, default_value_t = 100)]
    pub frame_ms: u32,
}

/// One drawn instant.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Steps taken.
    pub t: usize,
    /// Every agent.
    pub agents: Vec<AgentState>,
    /// Every target (acquired ones too).
    pub targets: Vec<Target>,
    /// Lidar readings per agent, in [0, 1] of the max range.
    pub lidar: Vec<Vec<f32>>,
    /// Adjacency within r_c, `[i][j]`.
    pub adjacency: Vec<u8>,
    /// Targets acquired so far.
    pub acquired: u32,
}

/// What the frames need besides themselves.
pub struct Scene {
    /// Arena side d, m.
    pub arena: f64,
    /// Lidar max range per kind (holonomic, diff-drive), m.
    pub ranges: [f64; 2],
    /// Target disc radius, m.
    pub target_radius: f64,
    /// r_c, m.
    pub comm_radius: f64,
    /// The filter's parameters (its kind picks the drawn safety sets).
    pub filter: FilterParams,
    /// Steps of the episode at most.
    pub max_steps: usize,
}

/// Runs one episode of env 0 of `seed` and records its frames (the initial state first).
pub fn record(cfg: &Config, policy: EvalPolicy<'_>, seed: u64, steps: usize) -> anyhow::Result<(Scene, Vec<Frame>)> {
    let n_rays = cfg.env.sensing.n_rays as usize;
    let env0 = sim::VecEnv::new(&cfg.env, 1, seed)?;
    let obs_dim = env0.layout().obs_dim;
    let mut frames = vec![frame_of(0, &env0, &initial_obs(&env0)?, obs_dim, n_rays, 0)];
    let mut ended = false;
    evaluate_with(cfg, policy, EvalSpec { episodes: 1, steps, seed }, |t, envs, out| {
        if ended {
            return;
        }
        if out.done[0] == 1 {
            // The env has reset already: the last frame is the previous one with the
            // targets as the episode ended.
            ended = true;
            let ep = envs.last_episode(0);
            let mut last = frames.last().cloned().expect("the initial frame");
            last.t = t + 1;
            last.acquired = ep.targets_acquired;
            for (g, s) in last.targets.iter_mut().zip(&ep.target_step) {
                g.acquired = s.is_some();
            }
            frames.push(last);
        } else {
            let acquired = envs.episode(0).targets_acquired;
            frames.push(frame_of(t + 1, envs, &out.obs, obs_dim, n_rays, acquired));
        }
    })?;
    let scene = Scene {
        arena: cfg.env.arena_size,
        ranges: [cfg.env.sensing.range_holonomic, cfg.env.sensing.range_diff_drive],
        target_radius: cfg.env.targets.radius,
        comm_radius: cfg.env.comm.comm_radius,
        filter: env0.params().filter.clone(),
        max_steps: steps,
    };
    Ok((scene, frames))
}

fn initial_obs(envs: &sim::VecEnv) -> anyhow::Result<Vec<f32>> {
    let mut out = sim::StepOutput::new(envs.layout());
    envs.observe(out.buffers())?;
    Ok(out.obs)
}

fn frame_of(t: usize, envs: &sim::VecEnv, obs: &[f32], obs_dim: usize, n_rays: usize, acquired: u32) -> Frame {
    let env = envs.env(0);
    let n = env.agents().len();
    let lidar = (0..n).map(|i| obs[i * obs_dim..i * obs_dim + n_rays].to_vec()).collect();
    let mut adjacency = vec![0u8; n * n];
    for i in 0..n {
        for j in 0..n {
            let d = (env.agents()[i].pos - env.agents()[j].pos).norm();
            adjacency[i * n + j] = u8::from(i != j && d <= envs.params().cfg.comm.comm_radius);
        }
    }
    Frame { t, agents: env.agents().to_vec(), targets: env.targets().to_vec(), lidar, adjacency, acquired }
}

fn agent_color(agents: &[AgentState], i: usize) -> RGBColor {
    match agents[i].kind {
        AgentKind::DiffDrive => DIFF_DRIVE_COLOR,
        AgentKind::Holonomic => {
            let rank = agents[..i].iter().filter(|a| a.kind == AgentKind::Holonomic).count();
            HOLONOMIC_COLORS[rank % HOLONOMIC_COLORS.len()]
        }
    }
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws one frame (and, for the SVG, the trajectories up to it).
fn draw_frame<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    scene: &Scene,
    f: &Frame,
    trails: Option<&[Vec<Vec2>]>,
) -> DrawResult<DB> {
    area.fill(&WHITE)?;
    let h = scene.arena / 2.0;
    let (w, _) = area.dim_in_pixel();
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!("t = {:>3}/{}   targets {}/{}", f.t, scene.max_steps, f.acquired, f.targets.len()),
            ("sans-serif", 18),
        )
        .margin(8)
        .build_cartesian_2d(-h..h, -h..h)?;
    let px_per_m = (w as f64 - 16.0) / scene.arena;
    let px = |m: f64| (m * px_per_m).round().max(1.0) as i32;
    // The arena's walls.
    chart.draw_series(std::iter::once(Rectangle::new([(-h, -h), (h, h)], BLACK.stroke_width(2))))?;
    // Targets, acquired ones faded.
    for g in &f.targets {
        let style = if g.acquired { RGBColor(200, 200, 200).filled() } else { RGBColor(214, 39, 40).filled() };
        chart.draw_series(std::iter::once(Circle::new((g.pos.x, g.pos.y), px(scene.target_radius), style)))?;
    }
    let n = f.agents.len();
    // Communication edges within r_c.
    for i in 0..n {
        for j in i + 1..n {
            if f.adjacency[i * n + j] == 1 {
                let (a, b) = (f.agents[i].pos, f.agents[j].pos);
                chart
                    .draw_series(LineSeries::new([(a.x, a.y), (b.x, b.y)], RGBColor(120, 120, 220).stroke_width(1)))?;
            }
        }
    }
    // Each agent's safety sets around its neighbours (as its filter sees them).
    for i in 0..n {
        for j in 0..n {
            if f.adjacency[i * n + j] == 0 {
                continue;
            }
            let (ego, nb) = (&f.agents[i], &f.agents[j]);
            let c = agent_color(&f.agents, i).mix(0.35);
            match scene.filter.kind {
                FilterKind::Paper => match CollisionSet::paper(&scene.filter, ego, nb) {
                    CollisionSet::Box { centre, half } => {
                        chart.draw_series(std::iter::once(Rectangle::new(
                            [(centre.x - half, centre.y - half), (centre.x + half, centre.y + half)],
                            c.stroke_width(1),
                        )))?;
                    }
                    CollisionSet::Disc { centre, radius } => {
                        chart.draw_series(std::iter::once(Circle::new(
                            (centre.x, centre.y),
                            px(radius),
                            c.stroke_width(1),
                        )))?;
                    }
                },
                FilterKind::Braking => {
                    let r = ego.radius
                        + nb.radius
                        + stopping_distance(&scene.filter, nb.vel.norm())
                        + stopping_distance(&scene.filter, ego.vel.norm())
                        + scene.filter.d_safe;
                    chart.draw_series(std::iter::once(Circle::new((nb.pos.x, nb.pos.y), px(r), c.stroke_width(1))))?;
                }
                FilterKind::Off => {}
            }
        }
    }
    // Trajectories (SVG).
    if let Some(trails) = trails {
        for (i, tr) in trails.iter().enumerate() {
            let c = agent_color(&f.agents, i);
            chart.draw_series(LineSeries::new(tr.iter().map(|p| (p.x, p.y)), c.mix(0.7).stroke_width(2)))?;
        }
    }
    // Lidar rays: to the reading (a hit drawn darker).
    for (i, a) in f.agents.iter().enumerate() {
        let k = f.lidar[i].len().max(1);
        let range = scene.ranges[usize::from(a.kind == AgentKind::DiffDrive)];
        let frame = if a.kind == AgentKind::DiffDrive { a.heading } else { 0.0 };
        for (r, &reading) in f.lidar[i].iter().enumerate() {
            let ang = frame + 2.0 * std::f64::consts::PI * r as f64 / k as f64;
            let len = reading as f64 * range;
            let end = a.pos + Vec2::new(ang.cos(), ang.sin()) * len;
            let color = if reading < 1.0 { RGBColor(214, 39, 40).mix(0.8) } else { RGBColor(160, 160, 160).mix(0.35) };
            chart.draw_series(LineSeries::new([(a.pos.x, a.pos.y), (end.x, end.y)], color.stroke_width(1)))?;
        }
    }
    // Agents by type: holonomic discs, diff-drive discs with a heading line.
    for (i, a) in f.agents.iter().enumerate() {
        let c = agent_color(&f.agents, i);
        chart.draw_series(std::iter::once(Circle::new((a.pos.x, a.pos.y), px(a.radius), c.filled())))?;
        chart.draw_series(std::iter::once(Circle::new((a.pos.x, a.pos.y), px(a.radius), BLACK.stroke_width(1))))?;
        if a.kind == AgentKind::DiffDrive {
            let tip = a.pos + Vec2::new(a.heading.cos(), a.heading.sin()) * a.radius * 1.6;
            chart.draw_series(LineSeries::new([(a.pos.x, a.pos.y), (tip.x, tip.y)], BLACK.stroke_width(3)))?;
        } else {
            let (x, y) = (a.pos.x, a.pos.y);
            let s = a.radius * 0.5;
            chart.draw_series(LineSeries::new([(x - s, y), (x + s, y)], BLACK.stroke_width(1)))?;
            chart.draw_series(LineSeries::new([(x, y - s), (x, y + s)], BLACK.stroke_width(1)))?;
        }
    }
    Ok(())
}

/// Writes `frames` to `out`: an animated GIF or one SVG with the trajectories.
pub fn write(out: &Path, scene: &Scene, frames: &[Frame], size: u32, frame_ms: u32) -> anyhow::Result<()> {
    crate::plots::figures::register_font();
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let ext = out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("gif") => {
            let root = BitMapBackend::gif(out, (size, size), frame_ms)
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?
                .into_drawing_area();
            for f in frames {
                draw_frame(&root, scene, f, None).map_err(|e| anyhow::anyhow!("{e}"))?;
                root.present().map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
            }
        }
        Some(e @ ("svg" | "png")) => {
            let n = frames.first().map_or(0, |f| f.agents.len());
            let trails: Vec<Vec<Vec2>> = (0..n).map(|i| frames.iter().map(|f| f.agents[i].pos).collect()).collect();
            let last = frames.last().context("no frame to draw")?;
            let failed = |e: String| anyhow::anyhow!("cannot write {}: {e}", out.display());
            if e == "svg" {
                let root = SVGBackend::new(out, (size, size)).into_drawing_area();
                draw_frame(&root, scene, last, Some(&trails)).map_err(|e| failed(e.to_string()))?;
                root.present().map_err(|e| failed(e.to_string()))?;
            } else {
                let root = BitMapBackend::new(out, (size, size)).into_drawing_area();
                draw_frame(&root, scene, last, Some(&trails)).map_err(|e| failed(e.to_string()))?;
                root.present().map_err(|e| failed(e.to_string()))?;
            }
        }
        _ => crate::usage_bail!("--out {}: expected a .gif, .svg or .png file", out.display()),
    }
    Ok(())
}

/// Runs `skein render`.
pub fn run(args: &RenderArgs) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    if !(64..=4096).contains(&args.size) {
        crate::usage_bail!("--size {}: expected 64 to 4096 pixels", args.size);
    }
    let loaded = load_policy(args.target.as_deref(), args.config.as_deref(), &args.sets, args.policy, "render")?;
    let cfg = &loaded.cfg;
    let policy = loaded.policy(args.policy);
    let seed = args.seed.unwrap_or(1_000_003 + cfg.train.seed);
    let steps = args.steps.unwrap_or(cfg.env.max_steps as usize);
    let (scene, frames) = record(cfg, policy, seed, steps)?;
    write(&args.out, &scene, &frames, args.size, args.frame_ms)?;
    tracing::info!(
        "skein render: {} frames of policy {} to {} in {:.2} s",
        frames.len(),
        policy.name(),
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
