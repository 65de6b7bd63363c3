//! The SOGM cache and samples on a simulated session: the dynamic channel of the ground truth
//! follows the simulator's actor tracks, and an unchanged cache is not rebuilt.

use crate::util::{annotated_warehouse, short_config};
use sogm::annotate;
use sogm::sogm::sample::{SampleSource, ticks};
use sogm::sogm::{self as cache, SogmConfig};

#[test]
fn dynamic_ground_truth_follows_the_actor_tracks_and_the_cache_is_incremental() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = sogm::sim::SimConfig {
        actors: 25,
        ..short_config(21, 10.0)
    };
    let (s, wh) = annotated_warehouse(&cfg, dir.path());
    let sc = SogmConfig::default();
    let first = cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    assert_eq!(first.frames, 100);
    assert_eq!(first.frames_rebuilt, 100);
    assert!(
        first.bytes_per_frame_2d < first.bytes_per_frame_raw / 10.0,
        "{first:?}"
    );
    let again = cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    assert_eq!(
        (again.frames_rebuilt, again.sessions_rewritten),
        (0, 0),
        "unchanged labels rebuild nothing"
    );

    let session = annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let src = SampleSource::load(&wh, &session).expect("source");
    let valid = src.valid(&sc);
    assert_eq!(valid.first(), Some(&2), "two past frames are needed");
    let limits = cache::neighbour_limits(&wh, &src, &sc).expect("limits");
    // The map frame is the odometry frame: the robot's start pose in the world.
    let (x0, y0, yaw0) = (s.truth[0][0], s.truth[0][1], s.truth[0][2]);
    let to_map = |p: [f64; 2]| {
        let (dx, dy) = (p[0] - x0, p[1] - y0);
        [
            yaw0.cos() * dx + yaw0.sin() * dy,
            -yaw0.sin() * dx + yaw0.cos() * dy,
        ]
    };
    let t = ticks(&sc);
    let (mut occupied, mut near) = (0usize, 0usize);
    for &k in valid.iter().step_by(10) {
        let sample = src.sample(k, &sc, 0, &limits, false);
        for (si, &ts) in sample.stamps.iter().enumerate().step_by(5) {
            let step = ((k as f64 + ts as f64 / 0.1).round() as usize) * s.frame_step;
            let actors: Vec<[f64; 2]> = s.actors[step.min(s.actors.len() - 1)]
                .iter()
                .map(|a| to_map(a.0))
                .collect();
            for i in 0..sample.grid {
                for j in 0..sample.grid {
                    if sample.at(si, i, j, 2) < 0.5 {
                        continue;
                    }
                    occupied += 1;
                    let c = [
                        t[i] as f64 + sample.origin[0],
                        t[j] as f64 + sample.origin[1],
                    ];
                    let d = actors
                        .iter()
                        .map(|a| (a[0] - c[0]).hypot(a[1] - c[1]))
                        .fold(f64::INFINITY, f64::min);
                    if d < 0.6 {
                        near += 1;
                    }
                }
            }
        }
    }
    eprintln!("dynamic cells near a true actor: {near} of {occupied}");
    assert!(
        occupied > 50,
        "some people are seen ({occupied} dynamic cells)"
    );
    let frac = near as f64 / occupied as f64;
    assert!(
        frac > 0.9,
        "dynamic cells within 0.6 m of a true actor position at their stamp: {frac:.3} of {occupied}"
    );
}

/// The 3D-to-2D projection and the ground truth share one grid, also under augmentation: the
/// cells a dynamic input point pools into are, nearly always, dynamic at t = 0 in the target.
/// A rotation or axis mismatch between the two would leave the 2D front-end learning from
/// features in the wrong cells.
#[test]
fn projected_points_land_on_their_own_cells_of_the_ground_truth() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = sogm::sim::SimConfig {
        actors: 25,
        ..short_config(23, 6.0)
    };
    let (_, wh) = annotated_warehouse(&cfg, dir.path());
    let sc = SogmConfig::default();
    cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    let session = annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let src = SampleSource::load(&wh, &session).expect("source");
    let limits = cache::neighbour_limits(&wh, &src, &sc).expect("limits");
    for augment in [false, true] {
        let (mut hits, mut total) = (0usize, 0usize);
        for &k in src.valid(&sc).iter().step_by(7) {
            let s = src.sample(k, &sc, 3, &limits, augment);
            let now = s
                .stamps
                .iter()
                .position(|t| t.abs() < 1e-6)
                .expect("t = 0 stamp");
            let m = sc.max_2d_pools;
            let shadow = s.points.len() as u32;
            for cell in 0..s.grid * s.grid {
                for &p in &s.pools_2d[cell * m..(cell + 1) * m] {
                    // Points of the current frame (feature 0: age 0) labelled dynamic.
                    if p == shadow || s.labels[p as usize] != 4 || s.features[p as usize][0] < 0.5 {
                        continue;
                    }
                    total += 1;
                    hits += (s.sogm[(now * s.grid * s.grid + cell) * 3 + 2] > 0.01) as usize;
                }
            }
        }
        eprintln!("augment {augment}: {hits} of {total}");
        assert!(
            total > 30,
            "augment {augment}: {total} dynamic points pooled"
        );
        let frac = hits as f64 / total as f64;
        assert!(
            frac > 0.8,
            "augment {augment}: {frac:.3} of {total} pooled dynamic points fall on dynamic target cells"
        );
    }
}
