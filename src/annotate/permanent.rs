//! The permanent map: in memory, as the last annotation run recorded it, and its refinement by
//! each later session, removing points seen through in at least `refine_threshold` of some
//! session's observations, ground protected (reference-implementation.md section 1.5).

use super::{AnnotateConfig, AnnotateError, DayState, labels, tables};
use crate::warehouse::Warehouse;

/// The permanent map in memory.
#[derive(Default, Clone)]
pub(crate) struct Permanent {
    pub id: Vec<i64>,
    pub pts: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub scores: Vec<f32>,
    pub session: Vec<String>,
    pub max_ratio: Vec<f32>,
}

/// The latest permanent map (the version the last annotation run recorded), the points of every
/// session; empty before any run.
pub fn permanent_map(wh: &Warehouse) -> Result<Vec<[f32; 3]>, AnnotateError> {
    let Some(last) = tables::last_run(wh)? else {
        return Ok(vec![]);
    };
    Ok(tables::read_permanent(wh, last.permanent_version)?.pts)
}

/// The permanent map a robot driving `session` would have had: the points of the latest
/// permanent map (the version the last annotation run recorded) that earlier sessions built,
/// none of `session`'s own. Empty before any run, and for the mapping session itself, whose
/// map was derived from its own frames. The latest version may miss points that `session`
/// itself saw through (its refinement): that can only help a baseline using it.
pub fn permanent_map_before(wh: &Warehouse, session: &str) -> Result<Vec<[f32; 3]>, AnnotateError> {
    let Some(last) = tables::last_run(wh)? else {
        return Ok(vec![]);
    };
    let p = tables::read_permanent(wh, last.permanent_version)?;
    Ok(p.pts
        .into_iter()
        .zip(p.session)
        .filter(|(_, s)| s != session)
        .map(|(x, _)| x)
        .collect())
}

/// Section 1.5: max pass ratio over sessions per permanent point, removal at the threshold,
/// ground protected.
pub(super) fn refine(perm: &mut Permanent, st: &DayState, cfg: &AnnotateConfig) {
    let pos: std::collections::HashMap<i64, usize> =
        perm.id.iter().enumerate().map(|(i, id)| (*id, i)).collect();
    for i in 0..st.pts.len() {
        if st.perm_id[i] >= 0 {
            if let Some(&j) = pos.get(&st.perm_id[i]) {
                let r = labels::pass_ratio(st.seen[i], st.passes[i], cfg.min_rays);
                perm.max_ratio[j] = perm.max_ratio[j].max(r);
            }
        }
    }
    let (ground, _) = labels::ground(&perm.pts, &perm.normals, cfg, cfg.seed);
    let keep: Vec<bool> = (0..perm.id.len())
        .map(|j| ground[j] || perm.max_ratio[j] < cfg.refine_threshold)
        .collect();
    let mut k = 0;
    for j in 0..perm.id.len() {
        if keep[j] {
            perm.id[k] = perm.id[j];
            perm.pts[k] = perm.pts[j];
            perm.normals[k] = perm.normals[j];
            perm.scores[k] = perm.scores[j];
            perm.session[k] = perm.session[j].clone();
            perm.max_ratio[k] = perm.max_ratio[j];
            k += 1;
        }
    }
    perm.id.truncate(k);
    perm.pts.truncate(k);
    perm.normals.truncate(k);
    perm.scores.truncate(k);
    perm.session.truncate(k);
    perm.max_ratio.truncate(k);
}
