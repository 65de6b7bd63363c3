//! The incremental annotation run (`sogm annotate`): every session not annotated yet is mapped
//! by SLAM against the permanent map, ray-traced against its day map and back-projected, the
//! permanent map built or refined; then earlier sessions are relabelled against the final
//! permanent map where it changed, new ones labelled, and everything committed in one run
//! (reference-implementation.md sections 1.4 to 1.6).

use super::day::{Relabelled, backproject, label_session, relabel_points};
use super::permanent::refine;
use super::{
    AnnotateConfig, AnnotateError, AnnotateReport, DayState, FailedSession, Permanent, SlamSummary,
    labels, lidar_sessions, raytrace, tables,
};
use crate::slam::input::SessionInput;
use crate::slam::map::PointMap;
use crate::slam::{self, SlamConfig};
use crate::warehouse::Warehouse;
use nalgebra::Isometry3;
use rayon::prelude::*;

/// Runs annotation over every session not annotated yet and relabels earlier ones.
pub fn annotate(
    wh: &Warehouse,
    slam_cfg: &SlamConfig,
    cfg: &AnnotateConfig,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<AnnotateReport, AnnotateError> {
    let started = std::time::Instant::now();
    let mut rep = AnnotateReport::default();
    let last = tables::last_run(wh)?;
    let done: Vec<String> = last
        .as_ref()
        .map(|r| r.sessions.clone())
        .unwrap_or_default();
    tables::remove_unlisted(wh, &done)?;
    let all = lidar_sessions(wh)?;
    let mut mapping = last
        .as_ref()
        .map(|r| r.mapping_session.clone())
        .filter(|s| !s.is_empty());
    // A set: at 10,000 sessions a list scan per session is 10^8 comparisons.
    let done_set: std::collections::HashSet<&String> = done.iter().collect();
    let mut todo: Vec<String> = all
        .iter()
        .filter(|s| !done_set.contains(s))
        .cloned()
        .collect();
    drop(done_set);
    if mapping.is_none() {
        let m = match &cfg.mapping_session {
            Some(m) if all.contains(m) => m.clone(),
            Some(m) => return Err(AnnotateError::NoMappingSession(m.clone())),
            None => match todo.first() {
                Some(s) => s.clone(),
                None => return Ok(rep),
            },
        };
        // The mapping session goes first.
        todo.retain(|s| *s != m);
        todo.insert(0, m.clone());
        mapping = Some(m);
    }
    rep.mapping_session = mapping.clone();
    rep.run = last.as_ref().map(|r| r.run + 1).unwrap_or(1);
    if todo.is_empty() {
        rep.sessions = done;
        return Ok(rep);
    }
    let mut perm = match &last {
        Some(r) => tables::read_permanent(wh, r.permanent_version)?,
        None => Permanent::default(),
    };
    // What the run read before its first session: the last run, the stale-file check, the
    // session list and the permanent map (BENCHMARKS.md, "Scale").
    rep.timings
        .insert("prepare".into(), started.elapsed().as_secs_f64());
    let perm_before = perm.id.len();
    let perm_start: Vec<(i64, [f32; 3])> = perm
        .id
        .iter()
        .copied()
        .zip(perm.pts.iter().copied())
        .collect();
    let mut perm_created = 0usize;
    let mut states: Vec<DayState> = Vec::new();
    let time = |k: &str, t: f64, rep: &mut AnnotateReport| {
        *rep.timings.entry(k.to_string()).or_default() += t
    };
    for (ord, s) in todo.iter().enumerate() {
        let ordinal = (done.len() + ord) as i64;
        let t0 = std::time::Instant::now();
        let input = SessionInput::load(wh, s, slam_cfg, Isometry3::identity())?;
        let mut map = PointMap::new(
            slam_cfg.map_dl_m,
            slam_cfg.target_dl_m,
            slam_cfg.max_pairing_m,
        );
        for i in 0..perm.id.len() {
            map.insert(
                perm.pts[i],
                perm.normals[i],
                perm.scores[i],
                -1,
                perm.id[i],
                slam_cfg.min_target_score,
            );
        }
        let nf = input.frames.len() as u64;
        let r = slam::run(slam_cfg, &input, map, &|k| {
            progress(&format!("slam {}", &s[..8.min(s.len())]), k as u64, nf)
        });
        time("load", t0.elapsed().as_secs_f64() - r.seconds, &mut rep);
        time("slam", r.seconds, &mut rep);
        for (k, v) in &r.parts {
            time(&format!("slam.{k}"), *v, &mut rep);
        }
        rep.warnings.extend(
            r.warnings
                .iter()
                .map(|w| format!("{}: {w}", &s[..8.min(s.len())])),
        );
        if let Some(reason) = r.failure {
            rep.failed.push(FailedSession {
                session: s.clone(),
                reason,
            });
            if perm.id.is_empty() {
                // Without the mapping session there is no map frame to localise the rest in.
                break;
            }
            continue;
        }
        let t1 = std::time::Instant::now();
        let desk = slam::deskew_with_poses(&input, &r.poses);
        let traced = std::sync::atomic::AtomicU64::new(0);
        let counts = raytrace::trace(cfg, &r.map, &desk, &r.poses, &|| {
            let k = traced.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(&format!("raytrace {}", &s[..8.min(s.len())]), k, nf);
        });
        rep.ray_checks += counts.checks;
        time("raytrace", t1.elapsed().as_secs_f64(), &mut rep);
        let t2 = std::time::Instant::now();
        // Back-projection index: nearest day-map point of every lidar point.
        let per_frame = backproject(cfg, &r.map, &desk, &r.poses);
        let map = r.map;
        let mut st = DayState {
            session: s.clone(),
            pts: map.pts,
            normals: map.normals,
            scores: map.scores,
            first_frame: map.first_frame,
            perm_id: map.perm_id,
            seen: counts.seen,
            passes: counts.passes,
            map_labels: None,
            point_frame: vec![],
            point_map: vec![],
            point_labels: None,
            poses: None,
        };
        for (k, v) in per_frame.into_iter().enumerate() {
            st.point_frame
                .extend(std::iter::repeat_n(input.frames[k].index, v.len()));
            st.point_map.extend(v);
        }
        time("backproject", t2.elapsed().as_secs_f64(), &mut rep);
        let t3 = std::time::Instant::now();
        if perm.id.is_empty() {
            // Mapping session: its non-dynamic points are the first permanent map.
            let d = st.day_map();
            let lab = labels::label_map(&d, &labels::PermIndex::new(&[], &[], cfg), cfg, cfg.seed);
            for i in 0..st.pts.len() {
                if lab[i] != crate::geom::label::DYNAMIC {
                    let id = (ordinal << 32) | i as i64;
                    st.perm_id[i] = id;
                    perm.id.push(id);
                    perm.pts.push(st.pts[i]);
                    perm.normals.push(st.normals[i]);
                    perm.scores.push(st.scores[i]);
                    perm.session.push(s.clone());
                    perm.max_ratio
                        .push(labels::pass_ratio(st.seen[i], st.passes[i], cfg.min_rays));
                    perm_created += 1;
                }
            }
        } else {
            refine(&mut perm, &st, cfg);
        }
        time("refine", t3.elapsed().as_secs_f64(), &mut rep);
        let fits = r.fits.clone();
        let path: f64 = r
            .poses
            .windows(2)
            .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
            .sum();
        rep.slam.push(SlamSummary {
            session: s.clone(),
            frames: r.poses.len(),
            frames_per_s: r.poses.len() as f64 / r.seconds.max(1e-9),
            mean_iterations: fits.iter().map(|f| f.iterations as f64).sum::<f64>()
                / fits.len().max(1) as f64,
            untrusted_frames: fits.iter().filter(|f| !f.trusted).count(),
            path_length_m: path,
            map_points: st.pts.len(),
        });
        st.poses = Some((
            input.frames.iter().map(|f| f.index).collect(),
            input.frames.iter().map(|f| f.stamp_ns).collect(),
            r.poses,
            fits,
        ));
        rep.added.push(s.clone());
        states.push(st);
    }
    if rep.added.is_empty() {
        rep.sessions = done;
        rep.seconds = started.elapsed().as_secs_f64();
        return Ok(rep);
    }
    // Final labels of every annotated session against the final permanent map.
    let t4 = std::time::Instant::now();
    let perm_index = labels::PermIndex::new(&perm.id, &perm.pts, cfg);
    let mut sessions: Vec<String> = done.clone();
    sessions.extend(rep.added.iter().cloned());
    let writes = tables::Writes::new(wh, rep.run, &done);
    // Earlier sessions were labelled against the map as the last run left it; this run only
    // removed points from it, so each is brought up to date locally and rewritten only if a
    // label changed.
    let (ids, pts): (std::collections::HashSet<i64>, Vec<[f32; 3]>) = perm_start
        .into_iter()
        .filter(|(id, _)| !perm_index.ids.contains(id))
        .unzip();
    let removed = labels::Removed { ids, pts };
    let reach = tables::sessions_within(wh, &done, &removed.pts, 2.0 * cfg.still_margin_m)?;
    // Two sessions at a time on two cores: reading and writing Parquet is single-threaded.
    let relabelled: Vec<Relabelled> = reach
        .par_iter()
        .with_max_len(1)
        .map(|s| {
            progress(&format!("relabel {}", &s[..8.min(s.len())]), 0, 1);
            let mut st = tables::read_day_map(wh, s)?;
            let mut lab = st.map_labels.take().unwrap_or_default();
            let d = st.day_map();
            let changed = labels::relabel_after_removal(&d, &mut lab, &perm_index, &removed, cfg);
            st.map_labels = Some(lab);
            let mut out = Relabelled::default();
            if !changed.is_empty() {
                tables::read_point_index(wh, &mut st)?;
                out = relabel_points(&mut st, &changed);
                writes.day(&st)?;
            }
            Ok(out)
        })
        .collect::<Result<_, AnnotateError>>()?;
    for r in relabelled {
        rep.frames_relabelled += r.frames;
        for (k, v) in r.points {
            *rep.points_changed.entry(k).or_default() += v;
        }
    }
    for st in &mut states {
        label_session(st, &perm_index, cfg, &mut rep, progress);
        writes.day(st)?;
    }
    time("label", t4.elapsed().as_secs_f64(), &mut rep);
    rep.permanent_removed = (perm_before + perm_created).saturating_sub(perm.id.len()) as u64;
    rep.permanent_points = perm.id.len() as u64;
    rep.sessions = sessions;
    rep.seconds = started.elapsed().as_secs_f64();
    let t5 = std::time::Instant::now();
    writes.commit(&perm, &rep)?;
    // After `seconds`, which the run's row records: the commit is timed but not in it.
    time("commit", t5.elapsed().as_secs_f64(), &mut rep);
    for (table, s) in wh.load_seconds() {
        rep.timings.insert(format!("snapshot.{table}"), s);
    }
    Ok(rep)
}
