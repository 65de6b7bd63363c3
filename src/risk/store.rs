//! The `risk_maps` table: a risk map's non-zero cells, one commit per (session, frame, source).

use super::RiskMap;

/// Stores a risk map in `risk_maps`: the cells above zero of every layer, in one commit that
/// replaces the rows of the same (session, frame, source). Returns the rows written and the
/// table version.
pub fn store(
    wh: &crate::warehouse::Warehouse,
    session: &str,
    frame: i32,
    stamp_ns: i64,
    source: &str,
    m: &RiskMap,
) -> Result<(usize, u64), crate::warehouse::WarehouseError> {
    use crate::warehouse::Table;
    use arrow::array::{ArrayRef, Float32Array, Int16Array, Int32Array, Int64Array, StringArray};
    let t = Table::RiskMaps;
    let cells = m.grid * m.grid;
    let (mut layer, mut xs, mut ys, mut r, mut st, mut dy) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for l in 0..m.layers {
        for i in 0..m.grid {
            for j in 0..m.grid {
                let c = i * m.grid + j;
                let v = m.risk[l * cells + c];
                if v > 0.0 {
                    layer.push(l as i16);
                    xs.push((m.corner[0] + i as f64 * m.dl_m as f64) as f32);
                    ys.push((m.corner[1] + j as f64 * m.dl_m as f64) as f32);
                    r.push(v);
                    st.push(m.static_risk[c]);
                    dy.push(m.dynamic_risk[l * cells + c]);
                }
            }
        }
    }
    let n = r.len();
    let cols: Vec<ArrayRef> = vec![
        std::sync::Arc::new(Int32Array::from(vec![frame; n])),
        std::sync::Arc::new(StringArray::from(vec![source; n])),
        std::sync::Arc::new(Int64Array::from(vec![stamp_ns; n])),
        std::sync::Arc::new(Int16Array::from(layer)),
        std::sync::Arc::new(Float32Array::from(vec![m.dt_s; n])),
        std::sync::Arc::new(Float32Array::from(xs)),
        std::sync::Arc::new(Float32Array::from(ys)),
        std::sync::Arc::new(Float32Array::from(r)),
        std::sync::Arc::new(Float32Array::from(st)),
        std::sync::Arc::new(Float32Array::from(dy)),
    ];
    let batch = arrow::record_batch::RecordBatch::try_new(t.file_schema(), cols).map_err(|e| {
        crate::warehouse::WarehouseError::Write {
            path: t.name().into(),
            msg: e.to_string(),
        }
    })?;
    // Files are named by their triple, plus a nonce so a replacement never overwrites a file
    // an older table version still points to.
    let safe: String = source
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect();
    let prefix = format!("{safe}-f{frame}-");
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let staged = wh.stage(
        t,
        session,
        &format!("{prefix}{nonce}"),
        0,
        &mut std::iter::once(batch),
    )?;
    let old_dir = format!("data/{session}/{prefix}");
    let removes: Vec<String> = wh
        .session_files(t, session, None)?
        .into_iter()
        .filter(|f| f.starts_with(&old_dir))
        .collect();
    let v = wh.commit(t, &[staged], &removes)?;
    Ok((n, v))
}
