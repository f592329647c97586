//! `kprl-sim`: look at the simulator — render a view, draw a top-down map with an
//! episode and a route, write episode sets.
//!
//! ```text
//! kprl-sim render --scene 2003 --pose 3.2,4.1,45 --out view.png [--width 256 --height 256]
//! kprl-sim map --scene 2003 --episode test.json --index 4 --out map.png [--oracle]
//! kprl-sim episodes --split test --count 240 --out test.json
//! ```
//! Scenes are named by seed: a number (`0` is the small built-in default scene), or
//! `train:K` / `test:K` for the K-th scene of a split. Poses are `x,y,yaw` with x, y in
//! metres and yaw in degrees counter-clockwise from +x (east).

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use runtime::msg::Frame;
use sim_backend::episode::{sample_episodes, summarize, EpisodeOutcome, MAX_STEPS};
use sim_backend::map::MapImage;
use sim_backend::nav::DistanceField;
use sim_backend::scene::{Split, AGENT_RADIUS};
use sim_backend::{EpisodeSet, Pose, Renderer, Scene, SimBackend, SimConfig};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "kprl-sim",
    about = "Render views, maps and episode sets of the kprl simulator"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render the camera view at a pose to a PNG.
    Render {
        /// Scene seed: a number (0 = built-in default scene), train:K or test:K.
        #[arg(long)]
        scene: String,
        /// Camera pose "x,y,yaw": metres, metres, degrees CCW from +x.
        #[arg(long, allow_hyphen_values = true)]
        pose: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 256)]
        width: u32,
        #[arg(long, default_value_t = 256)]
        height: u32,
        /// Also write the depth image (grey, white = 0 m, black = 8 m or more).
        #[arg(long)]
        depth_out: Option<PathBuf>,
    },
    /// Draw the top-down map, optionally with an episode (start green, goal red), its
    /// shortest path (dashed) and a trajectory (blue).
    Map {
        /// Scene seed: a number (0 = built-in default scene), train:K or test:K.
        #[arg(long)]
        scene: String,
        /// Episode-set JSON file (from `kprl-sim episodes`).
        #[arg(long)]
        episode: Option<PathBuf>,
        /// Which episode of the file.
        #[arg(long, default_value_t = 0)]
        index: usize,
        /// Trajectory JSON: an array of {"x":..,"y":..,"yaw":..} poses (yaw in radians).
        #[arg(long)]
        trajectory: Option<PathBuf>,
        /// Run the map-aware shortest-path expert (with actuation noise) from the start and
        /// draw its trajectory.
        #[arg(long)]
        oracle: bool,
        /// Pixels per metre.
        #[arg(long, default_value_t = 40.0)]
        scale: f32,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Sample an episode set for a split and write it as JSON.
    Episodes {
        /// train, val (scenes 3049-3056: for picking rules) or test.
        #[arg(long)]
        split: String,
        /// Number of episodes (spread round-robin over the split's scenes).
        #[arg(long)]
        count: usize,
        /// Sampling seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output JSON.
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_scene(s: &str) -> Result<u64> {
    if let Some((split, k)) = s.split_once(':') {
        let split: Split = split.parse().with_context(|| format!("scene {s:?}"))?;
        let k: usize = k
            .parse()
            .with_context(|| format!("scene {s:?}: {k:?} is not an index"))?;
        let seeds = split.seeds();
        return seeds.get(k).copied().with_context(|| {
            format!(
                "scene {s:?}: the {split:?} split has {} scenes (0..{})",
                seeds.len(),
                seeds.len() - 1
            )
        });
    }
    s.parse::<u64>()
        .with_context(|| format!("scene {s:?}: expected a seed number, train:K or test:K"))
}

fn parse_pose(s: &str) -> Result<Pose> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        bail!("pose {s:?}: expected \"x,y,yaw\" (metres, metres, degrees), e.g. 2.5,3.0,90");
    }
    let mut v = [0.0f64; 3];
    for (i, p) in parts.iter().enumerate() {
        v[i] = p
            .parse()
            .with_context(|| format!("pose {s:?}: {p:?} is not a number"))?;
        if !v[i].is_finite() {
            bail!("pose {s:?}: {p:?} is not finite");
        }
    }
    Ok(Pose::new(v[0], v[1], v[2].to_radians()))
}

fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    color: png::ColorType,
    data: &[u8],
) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc
        .write_header()
        .with_context(|| format!("writing {}", path.display()))?;
    w.write_image_data(data)
        .with_context(|| format!("writing {}", path.display()))?;
    w.finish()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn render(
    scene: &str,
    pose: &str,
    out: &Path,
    width: u32,
    height: u32,
    depth_out: Option<&Path>,
) -> Result<()> {
    let seed = parse_scene(scene)?;
    let pose = parse_pose(pose)?;
    if width == 0 || height == 0 || width > 4096 || height > 4096 {
        bail!("image size {width}x{height}: each side must be 1..=4096");
    }
    let scene = Scene::from_seed(seed);
    if pose.x < 0.0
        || pose.y < 0.0
        || pose.x >= scene.width_m() as f64
        || pose.y >= scene.height_m() as f64
    {
        bail!(
            "pose ({:.2}, {:.2}) is outside scene {seed}, which spans 0..{:.1} x 0..{:.1} m",
            pose.x,
            pose.y,
            scene.width_m(),
            scene.height_m()
        );
    }
    if scene.disk_collides(pose.x as f32, pose.y as f32, AGENT_RADIUS) {
        eprintln!("kprl-sim: warning: the pose is inside or touching a wall or furniture; the view will look odd");
    }
    let r = Renderer::new(width, height);
    let mut frame = Frame::new(width, height);
    let mut depth = vec![0.0f32; (width * height) as usize];
    r.render_with_depth(&scene, pose, &mut frame, &mut depth);
    write_png(out, width, height, png::ColorType::Rgb, &frame.rgb)?;
    if let Some(d) = depth_out {
        let g: Vec<u8> = depth
            .iter()
            .map(|&z| (255.0 * (1.0 - (z / 8.0).min(1.0))) as u8)
            .collect();
        write_png(d, width, height, png::ColorType::Grayscale, &g)?;
    }
    println!("wrote {} ({width}x{height}, scene {seed})", out.display());
    Ok(())
}

fn load_trajectory(path: &Path) -> Result<Vec<Pose>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading trajectory {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected a JSON array of {{\"x\":..,\"y\":..,\"yaw\":..}} poses",
            path.display()
        )
    })
}

#[allow(clippy::too_many_arguments)]
fn map(
    scene: &str,
    episode: Option<&Path>,
    index: usize,
    trajectory: Option<&Path>,
    oracle: bool,
    scale: f32,
    out: &Path,
) -> Result<()> {
    let seed = parse_scene(scene)?;
    if !(scale > 1.0 && scale <= 400.0) {
        bail!("--scale {scale}: expected 1..=400 pixels per metre");
    }
    let scene = Scene::from_seed(seed);
    let mut m = MapImage::of_scene(&scene, scale);
    let ep = match episode {
        Some(path) => {
            let set = EpisodeSet::load(path)?;
            let ep = set
                .get(index)
                .with_context(|| format!("{}", path.display()))?
                .clone();
            if ep.scene_seed != seed {
                bail!(
                    "{} episode {index} is in scene {}, not {seed}; pass --scene {}",
                    path.display(),
                    ep.scene_seed,
                    ep.scene_seed
                );
            }
            Some(ep)
        }
        None => None,
    };
    if (oracle || trajectory.is_some()) && ep.is_none() && trajectory.is_none() {
        bail!("--oracle needs --episode");
    }
    if let Some(ep) = &ep {
        let field = DistanceField::from_goal(
            &scene.nav,
            ep.goal.x as f32,
            ep.goal.y as f32,
            f32::INFINITY,
        )
        .context("the episode's goal is not navigable in this scene")?;
        let path = field.path_from(ep.start.x as f32, ep.start.y as f32);
        m.path(&path, [230, 140, 20], 2.0, true);
    }
    let mut traj: Vec<Pose> = match trajectory {
        Some(p) => load_trajectory(p)?,
        None => Vec::new(),
    };
    if oracle {
        let ep = ep.as_ref().context("--oracle needs --episode")?;
        let sim = SimBackend::new(Scene::from_seed(seed), SimConfig::default());
        sim.set_episode(ep)?;
        while !sim.episode_done() {
            let a = sim.oracle_action().context("oracle has no episode")?;
            sim.step(a);
        }
        let o: EpisodeOutcome = sim.outcome()?;
        let mm = summarize(&[o]);
        println!(
            "oracle: success {} in {} steps (max {MAX_STEPS}), path {:.2} m, geodesic {:.2} m, SPL {:.3}, collisions {}",
            o.success, o.steps, o.path_length, o.geodesic_start, mm.spl, o.collisions
        );
        traj = sim.trajectory();
    }
    if !traj.is_empty() {
        let pts: Vec<(f32, f32)> = traj.iter().map(|p| (p.x as f32, p.y as f32)).collect();
        m.path(&pts, [30, 80, 230], 2.5, false);
        if let Some(last) = traj.last() {
            m.disc(last.x as f32, last.y as f32, 3.0, [30, 80, 230]);
        }
    }
    if let Some(ep) = &ep {
        m.pose(ep.start, [40, 200, 60]);
        m.pose(ep.goal, [230, 40, 40]);
        println!("episode {index}: {ep}");
    }
    write_png(out, m.width, m.height, png::ColorType::Rgb, &m.rgb)?;
    println!(
        "wrote {} ({}x{}, scene {seed}, {} rooms, {} boxes)",
        out.display(),
        m.width,
        m.height,
        scene.rooms.len(),
        scene.boxes.len()
    );
    Ok(())
}

fn episodes(split: &str, count: usize, seed: u64, out: &Path) -> Result<()> {
    let split: Split = split.parse()?;
    if count == 0 {
        bail!("--count must be at least 1");
    }
    let set = sample_episodes(split, count, seed)?;
    set.save(out)?;
    println!(
        "wrote {} episodes ({split:?} split, seed {seed}) to {}",
        set.episodes.len(),
        out.display()
    );
    Ok(())
}

fn try_main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Render {
            scene,
            pose,
            out,
            width,
            height,
            depth_out,
        } => render(&scene, &pose, &out, width, height, depth_out.as_deref()),
        Cmd::Map {
            scene,
            episode,
            index,
            trajectory,
            oracle,
            scale,
            out,
        } => map(
            &scene,
            episode.as_deref(),
            index,
            trajectory.as_deref(),
            oracle,
            scale,
            &out,
        ),
        Cmd::Episodes {
            split,
            count,
            seed,
            out,
        } => episodes(&split, count, seed, &out),
    }
}

fn main() {
    if let Err(e) = try_main() {
        eprintln!("kprl-sim: {e:#}");
        std::process::exit(2);
    }
}
