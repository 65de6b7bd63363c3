//! The online baselines of `sogm eval sogm`: what they foresee at a frame depends on the sweeps
//! up to that frame only.

use crate::util::{annotated_warehouse, short_config};
use sogm::annotate;
use sogm::eval::sogm::track_session;
use sogm::sogm::sample::SampleSource;
use sogm::sogm::{self as cache, SogmConfig};
use sogm::track::TrackerConfig;

#[test]
fn online_baselines_read_nothing_after_their_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = sogm::sim::SimConfig {
        actors: 25,
        ..short_config(21, 10.0)
    };
    let (_, wh) = annotated_warehouse(&cfg, dir.path());
    let (sc, tc) = (SogmConfig::default(), TrackerConfig::default());
    cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    let session = annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    // The only session maps the world: no earlier session left it a permanent map.
    let permanent = annotate::permanent_map_before(&wh, &session).expect("permanent map");
    assert!(permanent.is_empty());
    let mut src = SampleSource::load(&wh, &session).expect("source");
    let n = src.frames.len();
    let scored: Vec<usize> = (20..n).step_by(20).collect();
    let full = track_session(&src.frames, &src.frames_2d, &permanent, &scored, &sc, &tc);
    assert_eq!(full.len(), scored.len());
    let mut people = 0;
    for &k in &scored {
        // The session cut after frame k: the same prediction at k.
        let cut = track_session(
            &src.frames[..=k],
            &src.frames_2d[..=k],
            &permanent,
            &[k],
            &sc,
            &tc,
        );
        assert_eq!(cut[&k].0, full[&k].0, "online prediction at frame {k}");
        assert_eq!(cut[&k].1, full[&k].1, "annotated reference at frame {k}");
        people += full[&k].0.future[9].len().min(1);
    }
    assert!(
        people * 2 >= scored.len(),
        "the online tracker foresees someone at 1 s in most scored frames ({people} of {})",
        scored.len()
    );
    // The frames after the first scored one moved 3 m away: the first prediction stays, a
    // later one changes.
    let k = scored[0];
    for f in &mut src.frames[k + 1..] {
        for p in &mut f.pts {
            p[0] += 3.0;
        }
    }
    let moved = track_session(&src.frames, &src.frames_2d, &permanent, &scored, &sc, &tc);
    assert_eq!(moved[&k].0, full[&k].0);
    assert!(
        scored[1..].iter().any(|j| moved[j].0 != full[j].0),
        "later frames do matter to later predictions"
    );
}

/// A sweep with no point in the network's input sphere (open space around the robot, a
/// sensor dropout) still gets a prediction: the 3D branch sees nothing and the 2D network
/// goes on from the history grids. (It panicked inside KPConv in closed-loop navigation.)
#[test]
fn the_shipped_model_predicts_on_a_sample_with_no_point() {
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = annotated_warehouse(&short_config(61, 5.0), dir.path());
    let session = annotate::annotated_sessions(&wh).expect("sessions")[0].clone();
    let base = SogmConfig::default();
    let net = sogm::eval::sogm::Predictor::load(
        &crate::util::repo().join("pretrained/office-flow"),
        &base,
    )
    .expect("shipped model");
    let sc = net.samples(&base);
    cache::build_cache(&wh, &sc, &|_, _, _| {}).expect("cache");
    let src = SampleSource::load_for(&wh, &session, &sc).expect("source");
    let limits = cache::neighbour_limits(&wh, &src, &sc).expect("limits");
    let k = *src.valid(&sc).first().expect("a frame with a full horizon");
    let mut s = src.sample(k, &sc, 0, &limits, false);
    let full = net.predict(&s, sc.n_2d_layers);
    s.points.clear();
    s.features.clear();
    s.labels.clear();
    for l in &mut s.pyramid {
        l.points.clear();
        l.neighbors.clear();
        l.pools.clear();
        l.upsamples.clear();
    }
    s.pools_2d.iter_mut().for_each(|i| *i = 0);
    let empty = net.predict(&s, sc.n_2d_layers);
    assert_eq!(empty.len(), full.len());
    assert!(
        empty
            .iter()
            .all(|p| p.is_finite() && (0.0..=1.0).contains(p))
    );
}
