//! Pictures of the observation for people (`benchmark render ...`): one BEV to a PNG, or a
//! whole episode to an animated GIF, in Roach's debug palette with the ego drawn in white.
//!
//! The RGB conversion is `sim::bev::to_rgb` (a pure function); this module only drives an
//! episode and writes files. By default the scripted expert (`sim::expert`, noise off) drives,
//! so the pictures show the observation of good driving: stops at lights and signs, yielding.
//! With `render --agent NAME` a trained planner drives instead (see
//! [`crate::leaderboard::trained_planner`]), and every infraction gets a marker where it
//! happened and a caption (its kind and time) for two seconds of the GIF, plus a PNG strip of
//! the frames at which they happened: the quickest way to see how a planner fails.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbImage, RgbaImage};
use sim::bev::{to_rgb, BevConfig};
use sim::geom::Pose;
use sim::infractions::Infraction;
use sim::map::Town;
use sim::policy::{Policy, PolicyInput};
use sim::weather::Weather;
use sim::{Env, Scenario};

/// What to render.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// Route index in the town.
    pub route: usize,
    /// Episode seed.
    pub seed: u64,
    /// Background vehicles.
    pub vehicles: usize,
    /// Walkers.
    pub walkers: usize,
    /// BEV size.
    pub bev: BevConfig,
    /// Steps to drive (the episode may end earlier).
    pub steps: u32,
    /// The reward's v_max and the expert's top speed [m/s].
    pub max_speed: f32,
}

/// An infraction as the pictures show it: the event and the frame it happened in.
#[derive(Clone, Debug)]
pub struct Moment {
    /// The event.
    pub event: Infraction,
    /// Index of the frame after the step that produced it.
    pub frame: usize,
}

/// A driven episode: RGB frames (size × size × 3, the reset frame first), the ego pose of each
/// frame, and the infractions.
#[derive(Clone, Debug)]
pub struct Episode {
    /// The frames.
    pub frames: Vec<Vec<u8>>,
    /// The ego pose of each frame.
    pub poses: Vec<Pose>,
    /// The infractions, in order.
    pub moments: Vec<Moment>,
    /// What the policy said it was doing at each frame ([`Policy::status`]: a hierarchical
    /// planner's skill), shown at the bottom of the frame.
    pub status: Vec<Option<String>>,
}

/// Drives the episode with `policy` and returns its frames and infractions.
pub fn drive(town: &Town, opt: &RenderOptions, policy: &mut dyn Policy) -> Result<Episode> {
    anyhow::ensure!(
        opt.route < town.routes.len(),
        "the town has {} routes; route {} does not exist",
        town.routes.len(),
        opt.route
    );
    let route = town
        .plan(opt.route)
        .with_context(|| format!("planning route {}", opt.route))?;
    let mut sc = Scenario::new(
        route,
        Weather::ClearNoon,
        opt.vehicles,
        opt.walkers,
        opt.seed,
    );
    sc.bev = Some(opt.bev);
    sc.max_speed = opt.max_speed;
    // Evaluation's reward: no terminal term (as the leaderboard scores planners).
    sc.terminal_reward = sim::reward::TerminalReward::None;
    let half = glam::Vec2::new(sc.vehicle.length / 2.0, sc.vehicle.width / 2.0);
    let mut env = Env::new(Arc::new(town.graph.clone()), sc);
    policy.reset(opt.seed);
    let first = env.reset().observation.expect("observations are on");
    let mut ep = Episode {
        frames: vec![to_rgb(&first.bev, Some(half))],
        poses: vec![env.ego_state().pose],
        moments: Vec::new(),
        status: vec![None],
    };
    for _ in 0..opt.steps {
        let a = policy.act(&PolicyInput::new(&env));
        let r = env.step(a);
        let obs = env.observation().expect("observations are on");
        ep.frames.push(to_rgb(&obs.bev, Some(half)));
        ep.poses.push(r.ego.pose);
        ep.status.push(policy.status());
        let frame = ep.frames.len() - 1;
        ep.moments
            .extend(r.events.iter().map(|&event| Moment { event, frame }));
        if r.termination.is_some() {
            break;
        }
    }
    Ok(ep)
}

/// Drives the episode with the scripted expert (noise off) and returns its frames.
pub fn episode_frames(town: &Town, opt: &RenderOptions) -> Result<Vec<Vec<u8>>> {
    let mut expert = sim::expert::Expert::default();
    Ok(drive(town, opt, &mut expert)?.frames)
}

/// How long a marker and caption stay on after their infraction [frames] (2 s at 10 Hz).
pub const MARK_FRAMES: usize = 20;

/// A readable name of an infraction kind ("red light", "collision with a vehicle").
pub fn kind_name(kind: sim::infractions::InfractionKind) -> &'static str {
    use sim::infractions::InfractionKind as K;
    match kind {
        K::CollisionWalker => "collision with a walker",
        K::CollisionVehicle => "collision with a vehicle",
        K::CollisionLayout => "collision with the layout",
        K::RedLight => "red light run",
        K::StopSign => "stop sign run",
        K::RouteDeviation => "route deviation",
        K::AgentBlocked => "blocked",
        K::Timeout => "route timeout",
    }
}

/// The upscaled frame `k` of `ep` with the markers and captions of the infractions of the
/// last [`MARK_FRAMES`] frames: a red ring where each happened (in the frame's ego-centred
/// view) and a line "t s: kind" per infraction at the top; the policy's status of the frame
/// (a hierarchical planner's skill; one line per line of it), if any, at the bottom.
pub fn annotated(ep: &Episode, k: usize, bev: BevConfig, scale: usize) -> Result<RgbImage> {
    let mut img = upscale(&ep.frames[k], bev.size, scale);
    let recent: Vec<&Moment> = ep
        .moments
        .iter()
        .filter(|m| m.frame <= k && k < m.frame + MARK_FRAMES)
        .collect();
    let pose = ep.poses[k];
    let n = (bev.size * scale) as i32;
    for m in &recent {
        let p = glam::Vec2::new(m.event.position[0], m.event.position[1]);
        let local = pose.to_local(p);
        let (x, y) = bev.ego_to_pixel(local.x, -local.y);
        let (cx, cy) = ((x * scale as f32) as i32, (y * scale as f32) as i32);
        let r = (2 * scale as i32).max(6);
        // A ring of two pixels.
        for dy in -r - 1..=r + 1 {
            for dx in -r - 1..=r + 1 {
                let d2 = dx * dx + dy * dy;
                if d2 >= (r - 1) * (r - 1) && d2 <= (r + 1) * (r + 1) {
                    let (px, py) = (cx + dx, cy + dy);
                    if px >= 0 && py >= 0 && px < n && py < n {
                        img.put_pixel(px as u32, py as u32, image::Rgb([255, 40, 40]));
                    }
                }
            }
        }
    }
    let size = (img.width(), img.height());
    let px = (n as f32 / 16.0).clamp(10.0, 18.0);
    if let Some(Some(text)) = ep.status.get(k) {
        let buf: &mut [u8] = &mut img;
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let from_bottom = (lines.len() - 1 - i) as f32 * px * 1.2 + px * 0.4;
            let y = n - from_bottom as i32;
            crate::charts::draw_text(buf, size, line, (4, y), px, (255, 255, 160))?;
        }
    }
    if !recent.is_empty() {
        let buf: &mut [u8] = &mut img;
        for (i, m) in recent.iter().enumerate() {
            let text = format!("{:.1} s: {}", m.event.time, kind_name(m.event.kind));
            let y = (px * 0.8 + i as f32 * px * 1.2) as i32;
            crate::charts::draw_text(buf, size, &text, (4, y), px, (255, 255, 255))?;
        }
    }
    Ok(img)
}

/// Writes the annotated episode as a GIF (see [`annotated`]).
pub fn write_annotated_gif(path: &Path, ep: &Episode, bev: BevConfig, scale: usize) -> Result<()> {
    let frames = (0..ep.frames.len())
        .map(|k| annotated(ep, k, bev, scale))
        .collect::<Result<Vec<_>>>()?;
    write_images_gif(path, frames)
}

/// Writes the frames of the infractions side by side as one PNG (at most `max` of them, the
/// first ones); `None` when the episode had none.
pub fn write_infraction_strip(
    path: &Path,
    ep: &Episode,
    bev: BevConfig,
    scale: usize,
    max: usize,
) -> Result<Option<usize>> {
    let mut frames: Vec<usize> = ep.moments.iter().map(|m| m.frame).collect();
    frames.dedup();
    frames.truncate(max);
    if frames.is_empty() {
        return Ok(None);
    }
    let side = (bev.size * scale) as u32;
    let mut strip = RgbImage::new(side * frames.len() as u32, side);
    for (i, &k) in frames.iter().enumerate() {
        let img = annotated(ep, k, bev, scale)?;
        image::imageops::replace(&mut strip, &img, (i as u32 * side) as i64, 0);
    }
    strip
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(Some(frames.len()))
}

/// Nearest-neighbour upscaling of a square RGB image of side `size` by `scale`.
pub fn upscale(rgb: &[u8], size: usize, scale: usize) -> RgbImage {
    let n = (size * scale) as u32;
    RgbImage::from_fn(n, n, |x, y| {
        let k = ((y as usize / scale) * size + x as usize / scale) * 3;
        image::Rgb([rgb[k], rgb[k + 1], rgb[k + 2]])
    })
}

/// Writes one frame as a PNG.
pub fn write_png(path: &Path, rgb: &[u8], size: usize, scale: usize) -> Result<()> {
    upscale(rgb, size, scale)
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes frames as an endlessly looping GIF at 10 frames per second (the simulation's rate).
pub fn write_gif(path: &Path, frames: &[Vec<u8>], size: usize, scale: usize) -> Result<()> {
    write_images_gif(path, frames.iter().map(|f| upscale(f, size, scale)))
}

/// Writes ready images as an endlessly looping GIF at 10 frames per second.
fn write_images_gif(path: &Path, frames: impl IntoIterator<Item = RgbImage>) -> Result<()> {
    let file = File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    for img in frames {
        let rgba: RgbaImage = image::DynamicImage::ImageRgb8(img).to_rgba8();
        enc.encode_frame(Frame::from_parts(
            rgba,
            0,
            0,
            Delay::from_numer_denom_ms(100, 1),
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::infractions::InfractionKind;

    fn episode(frames: usize, at: [f32; 2], frame: usize) -> Episode {
        Episode {
            frames: vec![vec![0; 32 * 32 * 3]; frames],
            poses: vec![Pose::new(glam::Vec2::ZERO, 0.0); frames],
            status: vec![None; frames],
            moments: vec![Moment {
                event: Infraction {
                    kind: InfractionKind::RedLight,
                    time: 1.5,
                    position: at,
                    other: None,
                },
                frame,
            }],
        }
    }

    fn red(img: &RgbImage) -> Vec<(u32, u32)> {
        img.enumerate_pixels()
            .filter(|(_, _, p)| p.0 == [255, 40, 40])
            .map(|(x, y, _)| (x, y))
            .collect()
    }

    #[test]
    fn an_infraction_is_ringed_where_it_happened_for_two_seconds_with_a_caption() {
        let bev = BevConfig::new(32);
        // 5 m ahead of the ego, 2 m to its left.
        let ep = episode(40, [5.0, 2.0], 3);
        let (x, y) = bev.ego_to_pixel(5.0, -2.0);
        let (cx, cy) = (x * 4.0, y * 4.0);
        let before = annotated(&ep, 2, bev, 4).unwrap();
        assert!(red(&before).is_empty(), "a marker before the infraction");
        let img = annotated(&ep, 3, bev, 4).unwrap();
        let ring = red(&img);
        assert!(!ring.is_empty(), "no marker");
        let (mx, my) = ring
            .iter()
            .fold((0.0, 0.0), |a, p| (a.0 + p.0 as f32, a.1 + p.1 as f32));
        let n = ring.len() as f32;
        assert!(
            (mx / n - cx).abs() < 2.0 && (my / n - cy).abs() < 2.0,
            "ring centred at ({}, {}), expected ({cx}, {cy})",
            mx / n,
            my / n
        );
        // The caption: light pixels in the top rows, none there in the plain frame.
        let lit = |img: &RgbImage| {
            (0..img.width())
                .flat_map(|x| (0..20).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0[0] > 128)
                .count()
        };
        assert!(lit(&img) > 20, "no caption");
        assert_eq!(lit(&before), 0);
        assert!(!red(&annotated(&ep, 3 + MARK_FRAMES - 1, bev, 4).unwrap()).is_empty());
        assert!(red(&annotated(&ep, 3 + MARK_FRAMES, bev, 4).unwrap()).is_empty());
    }

    /// A frame with a status (a hierarchical planner's skill) has it written in its bottom
    /// rows; a frame without one has nothing there.
    #[test]
    fn the_policy_status_is_captioned_at_the_bottom() {
        let bev = BevConfig::new(32);
        let mut ep = episode(4, [5.0, 2.0], 3);
        ep.status[1] = Some("skill 1, step 2/10".into());
        let lit = |img: &RgbImage| {
            let h = img.height();
            (0..img.width())
                .flat_map(|x| (h - 20..h).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0[0] > 128)
                .count()
        };
        assert!(
            lit(&annotated(&ep, 1, bev, 4).unwrap()) > 20,
            "no status caption"
        );
        assert_eq!(lit(&annotated(&ep, 0, bev, 4).unwrap()), 0);
    }

    #[test]
    fn the_strip_holds_one_frame_per_infraction_moment() {
        let bev = BevConfig::new(32);
        let dir = std::env::temp_dir().join(format!("strip-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.png");
        let mut ep = episode(10, [1.0, 0.0], 2);
        let mut second = ep.moments[0].clone();
        second.frame = 7;
        ep.moments.push(second.clone());
        // Two events in one frame make one picture.
        ep.moments.push(second);
        assert_eq!(
            write_infraction_strip(&path, &ep, bev, 2, 8).unwrap(),
            Some(2)
        );
        let img = image::open(&path).unwrap();
        assert_eq!((img.width(), img.height()), (2 * 64, 64));
        ep.moments.clear();
        assert_eq!(write_infraction_strip(&path, &ep, bev, 2, 8).unwrap(), None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
