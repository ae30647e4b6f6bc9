//! Pictures of the observation for people (`benchmark render ...`): one BEV to a PNG, or a
//! whole episode to an animated GIF, in Roach's debug palette with the ego drawn in white.
//!
//! The RGB conversion is `sim::bev::to_rgb` (a pure function); this module only drives an
//! episode and writes files. The scripted expert (`sim::expert`, noise off) drives, so the
//! pictures show the observation of good driving: stops at lights and signs, yielding.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbImage, RgbaImage};
use sim::bev::{to_rgb, BevConfig};
use sim::expert::Expert;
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
}

/// Drives the episode and returns its frames as RGB images (size × size × 3), the reset frame
/// first.
pub fn episode_frames(town: &Town, opt: &RenderOptions) -> Result<Vec<Vec<u8>>> {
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
    let half = glam::Vec2::new(sc.vehicle.length / 2.0, sc.vehicle.width / 2.0);
    let mut env = Env::new(Arc::new(town.graph.clone()), sc);
    let mut expert = Expert::default();
    expert.reset(opt.seed);
    let first = env.reset().observation.expect("observations are on");
    let mut frames = vec![to_rgb(&first.bev, Some(half))];
    for _ in 0..opt.steps {
        let a = expert.act(&PolicyInput::new(&env));
        let r = env.step(a);
        let obs = env.observation().expect("observations are on");
        frames.push(to_rgb(&obs.bev, Some(half)));
        if r.termination.is_some() {
            break;
        }
    }
    Ok(frames)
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
    let file = File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    for f in frames {
        let rgba: RgbaImage = image::DynamicImage::ImageRgb8(upscale(f, size, scale)).to_rgba8();
        enc.encode_frame(Frame::from_parts(
            rgba,
            0,
            0,
            Delay::from_numer_denom_ms(100, 1),
        ))?;
    }
    Ok(())
}
