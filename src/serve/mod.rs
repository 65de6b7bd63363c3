//! `sogm serve`: a read-only local dashboard over one warehouse, bound to 127.0.0.1 by default.
//!
//! Pages: the sessions (filterable, with frame counts, durations and label shares), one
//! session (its labelled map, a per-frame label timeline, its MCAP export), the model registry
//! with scores and aliases, the lineage graph of any model, table version or run, the reports
//! with their plots, and a model's SOGM predictions against the truth on a session, frame by
//! frame under a slider (the panels of the paper's figures, `eval::panels`).
//!
//! Nothing is written to the warehouse: every route is a GET, pictures and exports are built in
//! a scratch folder under the system's temporary directory (removed when the server stops), and
//! request paths reach the disk only through `data::inside`, which refuses any name that is not
//! a plain file name or that resolves outside the warehouse.

mod data;
mod pages;

use crate::eval::sogm::Predictor;
use crate::sogm::SogmConfig;
use crate::sogm::pyramid::Limits;
use crate::sogm::sample::SampleSource;
use crate::warehouse::{Warehouse, WarehouseError};
use axum::Router;
use axum::extract::{Path as UrlPath, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error("not found: {0}")]
    NotFound(String),
    #[error("refused: {0}")]
    Refused(String),
    #[error("{0}")]
    Read(String),
    #[error("cannot listen on {addr}: {msg}")]
    Bind { addr: String, msg: String },
}

impl IntoResponse for ServeError {
    fn into_response(self) -> Response {
        let code = match &self {
            ServeError::NotFound(_) => StatusCode::NOT_FOUND,
            ServeError::Refused(_) => StatusCode::FORBIDDEN,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        (code, pages::error(code.as_u16(), &self.to_string())).into_response()
    }
}

/// A name that may come from a request and name a file or folder: letters, digits, `-`, `_`,
/// `.` and `@`, not starting with a dot (so never `..`), at most 128 characters.
pub(crate) fn safe_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 128
        && !s.starts_with('.')
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '@'))
}

/// A model's predictions on one session, loaded once for the scrubbing page.
struct Loaded {
    model: String,
    session: String,
    net: Predictor,
    src: SampleSource,
    sc: SogmConfig,
    limits: Limits,
    valid: Vec<usize>,
    layer: usize,
}

struct App {
    root: PathBuf,
    /// The pipeline sections exports and predictions read (`opts.addr` is unused here).
    opts: ServeOptions,
    scratch: PathBuf,
    /// The last model and session scrubbed (one at a time: a session's points are large).
    loaded: Mutex<Option<Arc<Mutex<Loaded>>>>,
    /// The session summaries at the table versions they were read at: counting the labels of
    /// every session takes seconds, and they change only when a stage commits.
    sessions: Mutex<Option<(SessionsKey, Arc<Vec<data::SessionRow>>)>>,
}

type SessionsKey = (Option<u64>, Option<u64>);

impl App {
    fn open(&self) -> Result<Warehouse, ServeError> {
        Ok(Warehouse::open(&self.root)?)
    }

    fn sessions(&self, wh: &Warehouse) -> Result<Arc<Vec<data::SessionRow>>, ServeError> {
        use crate::warehouse::Table;
        let key = (wh.version(Table::Sessions)?, wh.version(Table::Labels)?);
        if let Ok(slot) = self.sessions.lock() {
            if let Some((_, rows)) = slot.as_ref().filter(|(k, _)| *k == key) {
                return Ok(rows.clone());
            }
        }
        let rows = Arc::new(data::sessions(wh)?);
        if let Ok(mut slot) = self.sessions.lock() {
            *slot = Some((key, rows.clone()));
        }
        Ok(rows)
    }
}

type Shared = Arc<App>;

/// Runs `f` off the async workers: the warehouse blocks on its own runtime.
async fn blocking(f: impl FnOnce() -> Result<Response, ServeError> + Send + 'static) -> Response {
    match tokio::task::spawn_blocking(f).await {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => e.into_response(),
        Err(e) => ServeError::Read(format!("request failed: {e}")).into_response(),
    }
}

fn png(bytes: Vec<u8>) -> Response {
    ([(header::CONTENT_TYPE, "image/png")], bytes).into_response()
}

fn read(path: &Path) -> Result<Vec<u8>, ServeError> {
    std::fs::read(path).map_err(|e| ServeError::Read(format!("{}: {e}", path.display())))
}

/// Where `serve` listens and what it reads.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub addr: std::net::SocketAddr,
    pub sogm: SogmConfig,
    pub risk: crate::risk::RiskConfig,
    pub tracker: crate::track::TrackerConfig,
}

/// Serves the dashboard of the warehouse at `root` until the process is stopped; `ready` is
/// called once with the address it listens on (port 0 picks a free one).
pub fn serve(
    root: &Path,
    opts: &ServeOptions,
    ready: impl FnOnce(std::net::SocketAddr),
) -> Result<(), ServeError> {
    if Warehouse::names_object_store(root) {
        return Err(ServeError::Refused(format!(
            "{} is an object store: the dashboard reads a local warehouse",
            root.display()
        )));
    }
    // Opening a warehouse creates its tables; a dashboard must not create one where a
    // mistyped --warehouse points.
    if !root.join("sessions").join("_delta_log").is_dir() {
        return Err(ServeError::NotFound(format!(
            "no warehouse at {}: pass --warehouse, or fill this one with `sogm ingest` or `sogm run`",
            root.display()
        )));
    }
    Warehouse::open(root)?;
    let scratch = std::env::temp_dir().join(format!("sogm-serve-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)
        .map_err(|e| ServeError::Read(format!("{}: {e}", scratch.display())))?;
    let app = Arc::new(App {
        root: root.to_path_buf(),
        opts: opts.clone(),
        scratch: scratch.clone(),
        loaded: Mutex::new(None),
        sessions: Mutex::new(None),
    });
    let router = Router::new()
        .route("/", get(sessions_page))
        .route("/sessions/{id}", get(session_page))
        .route("/sessions/{id}/map.png", get(session_map))
        .route("/sessions/{id}/export.mcap", get(session_export))
        .route("/models", get(models_page))
        .route("/lineage/{target}", get(lineage_page))
        .route("/reports", get(reports_page))
        .route("/reports/{name}", get(report_page))
        .route("/reports/{name}/{file}", get(report_file))
        .route("/predictions/{model}/{session}", get(predictions_page))
        .route("/predictions/{model}/{session}/{k}", get(prediction_frame))
        .route("/assets/style.css", get(|| async { css() }))
        .route("/assets/app.js", get(|| async { js() }))
        .fallback(|| async { ServeError::NotFound("no such page".into()).into_response() })
        .with_state(app);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_io()
        .build()
        .map_err(|e| ServeError::Read(e.to_string()))?;
    let result = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(opts.addr)
            .await
            .map_err(|e| ServeError::Bind {
                addr: opts.addr.to_string(),
                msg: e.to_string(),
            })?;
        let local = listener.local_addr().map_err(|e| ServeError::Bind {
            addr: opts.addr.to_string(),
            msg: e.to_string(),
        })?;
        ready(local);
        axum::serve(listener, router)
            .await
            .map_err(|e| ServeError::Read(e.to_string()))
    });
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

fn css() -> Response {
    (
        [(header::CONTENT_TYPE, "text/css")],
        include_str!("assets/style.css"),
    )
        .into_response()
}

fn js() -> Response {
    (
        [(header::CONTENT_TYPE, "text/javascript")],
        include_str!("assets/app.js"),
    )
        .into_response()
}

async fn sessions_page(State(app): State<Shared>) -> Response {
    blocking(move || {
        let wh = app.open()?;
        Ok(Html(pages::sessions(&app.sessions(&wh)?)).into_response())
    })
    .await
}

/// The session named by a request: a hex id or prefix, resolved against the sessions table.
fn session_arg(app: &App, wh: &Warehouse, id: &str) -> Result<data::SessionRow, ServeError> {
    if id.is_empty() || id.len() > 64 || !id.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(ServeError::NotFound(format!("{id:?} is not a session id")));
    }
    data::session(&app.sessions(wh)?, id)
}

async fn session_page(State(app): State<Shared>, UrlPath(id): UrlPath<String>) -> Response {
    blocking(move || {
        let wh = app.open()?;
        let s = session_arg(&app, &wh, &id)?;
        let timeline = data::timeline(&wh, &s.session_id)?;
        let models =
            crate::eval::models::list(&app.root).map_err(|e| ServeError::Read(e.to_string()))?;
        let ids: Vec<String> = models.into_iter().map(|m| m.id).collect();
        Ok(Html(pages::session(&s, &timeline, &ids)).into_response())
    })
    .await
}

async fn session_map(State(app): State<Shared>, UrlPath(id): UrlPath<String>) -> Response {
    blocking(move || {
        let wh = app.open()?;
        let s = session_arg(&app, &wh, &id)?;
        let out = app.scratch.join(format!("map-{}.png", s.session_id));
        if !out.exists() {
            crate::annotate::plot::map_png(&wh, Some(&s.session_id), &out, 0.1)
                .map_err(|e| ServeError::Read(e.to_string()))?;
        }
        Ok(png(read(&out)?))
    })
    .await
}

async fn session_export(State(app): State<Shared>, UrlPath(id): UrlPath<String>) -> Response {
    blocking(move || {
        let wh = app.open()?;
        let s = session_arg(&app, &wh, &id)?;
        let out = app.scratch.join(format!("{}.mcap", s.session_id));
        if !out.exists() {
            crate::export::export_session(
                &wh,
                &s.session_id,
                &crate::export::Settings {
                    sogm: &app.opts.sogm,
                    risk: &app.opts.risk,
                    tracker: &app.opts.tracker,
                },
                &out,
                &crate::export::Selection::default(),
                None,
            )
            .map_err(|e| ServeError::Read(e.to_string()))?;
        }
        let name = format!("attachment; filename=\"{:.16}.mcap\"", s.session_id);
        Ok((
            [
                (header::CONTENT_TYPE, "application/octet-stream".to_string()),
                (header::CONTENT_DISPOSITION, name),
            ],
            read(&out)?,
        )
            .into_response())
    })
    .await
}

async fn models_page(State(app): State<Shared>) -> Response {
    blocking(move || {
        let models =
            crate::eval::models::list(&app.root).map_err(|e| ServeError::Read(e.to_string()))?;
        let (aliases, history) = crate::warehouse::registry::aliases(&app.root)
            .map_err(|e| ServeError::Read(e.to_string()))?;
        Ok(Html(pages::models(&models, &aliases, &history)).into_response())
    })
    .await
}

async fn lineage_page(State(app): State<Shared>, UrlPath(target): UrlPath<String>) -> Response {
    blocking(move || {
        if !safe_name(&target) {
            return Err(ServeError::NotFound(format!("{target:?} names nothing")));
        }
        let wh = app.open()?;
        let g = crate::pipeline::lineage::lineage(&wh, &target)
            .map_err(|e| ServeError::NotFound(e.to_string()))?;
        Ok(Html(pages::lineage(&target, &g)).into_response())
    })
    .await
}

async fn reports_page(State(app): State<Shared>) -> Response {
    blocking(move || Ok(Html(pages::reports(&data::reports(&app.root)?)).into_response())).await
}

async fn report_page(State(app): State<Shared>, UrlPath(name): UrlPath<String>) -> Response {
    blocking(move || {
        let dir = data::inside(&app.root, &["reports"], &name)?;
        let r = data::reports(&app.root)?
            .into_iter()
            .find(|r| r.name == name)
            .ok_or_else(|| ServeError::NotFound(format!("no report {name}")))?;
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap_or_default();
        Ok(Html(pages::report(&r, &md)).into_response())
    })
    .await
}

async fn report_file(
    State(app): State<Shared>,
    UrlPath((name, file)): UrlPath<(String, String)>,
) -> Response {
    blocking(move || {
        let path = data::inside(&app.root, &["reports", &name], &file)?;
        let kind = match path.extension().and_then(|e| e.to_str()) {
            Some("png") => "image/png",
            Some("gif") => "image/gif",
            Some("html") => "text/html; charset=utf-8",
            Some("json") => "application/json",
            Some("md") => "text/markdown; charset=utf-8",
            _ => "application/octet-stream",
        };
        Ok(([(header::CONTENT_TYPE, kind)], read(&path)?).into_response())
    })
    .await
}

/// The loaded predictions of `model` on `session`, loading them when another pair was loaded.
fn predictions(app: &App, model: &str, session: &str) -> Result<Arc<Mutex<Loaded>>, ServeError> {
    if !safe_name(model) {
        return Err(ServeError::NotFound(format!("{model:?} is not a model")));
    }
    let wh = app.open()?;
    let s = session_arg(app, &wh, session)?;
    let mut slot = app
        .loaded
        .lock()
        .map_err(|_| ServeError::Read("a previous request failed while loading".into()))?;
    if let Some(l) = slot.as_ref() {
        let same = l
            .lock()
            .map(|l| l.model == model && l.session == s.session_id)
            .unwrap_or(false);
        if same {
            return Ok(l.clone());
        }
    }
    let dir = data::inside(&app.root, &["models"], model)?;
    let read = |e: String| ServeError::Read(format!("predictions of {model} on {session}: {e}"));
    let net = Predictor::load(&dir, &app.opts.sogm).map_err(|e| read(e.to_string()))?;
    let sc = net.samples(&app.opts.sogm);
    let src = SampleSource::load_for(&wh, &s.session_id, &sc).map_err(|e| read(e.to_string()))?;
    let limits = crate::sogm::neighbour_limits_read_only(&wh, &src, &sc);
    let valid = src.valid(&sc);
    let layer = crate::eval::panels::layer_2_5s(&sc);
    let l = Arc::new(Mutex::new(Loaded {
        model: model.to_string(),
        session: s.session_id,
        net,
        src,
        sc,
        limits,
        valid,
        layer,
    }));
    *slot = Some(l.clone());
    Ok(l)
}

async fn predictions_page(
    State(app): State<Shared>,
    UrlPath((model, session)): UrlPath<(String, String)>,
) -> Response {
    blocking(move || {
        let l = predictions(&app, &model, &session)?;
        let l = l
            .lock()
            .map_err(|_| ServeError::Read("a previous frame failed".into()))?;
        let t0 = l.src.frames.first().map_or(0, |f| f.stamp_ns);
        let times: Vec<f64> = l
            .valid
            .iter()
            .map(|&k| (l.src.frames[k].stamp_ns - t0) as f64 * 1e-9)
            .collect();
        Ok(Html(pages::predictions(&model, &l.session, &times)).into_response())
    })
    .await
}

async fn prediction_frame(
    State(app): State<Shared>,
    UrlPath((model, session, k)): UrlPath<(String, String, String)>,
) -> Response {
    blocking(move || {
        let k: usize = k
            .trim_end_matches(".png")
            .parse()
            .map_err(|_| ServeError::NotFound(format!("{k:?} is not a frame number")))?;
        let l = predictions(&app, &model, &session)?;
        let l = l
            .lock()
            .map_err(|_| ServeError::Read("a previous frame failed".into()))?;
        let &frame = l
            .valid
            .get(k)
            .ok_or_else(|| ServeError::NotFound(format!("frame {k} is past the last one")))?;
        let s = l.src.sample(frame, &l.sc, 0, &l.limits, false);
        let probs = l.net.predict_calibrated(&s, l.sc.n_2d_layers);
        let img = crate::eval::panels::panel(&s, &probs, l.layer);
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| ServeError::Read(e.to_string()))?;
        Ok(png(bytes))
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_names_never_climb() {
        for bad in ["..", "../x", "a/b", ".hidden", "", "a\\b", "x%2F..", "a b"] {
            assert!(!safe_name(bad), "{bad:?}");
        }
        for good in [
            "report.html",
            "8e928b16fa89d644",
            "labels@4",
            "ap_vs_time.png",
        ] {
            assert!(safe_name(good), "{good:?}");
        }
        let dir = tempfile::tempdir().expect("dir");
        std::fs::create_dir_all(dir.path().join("reports/m")).expect("mkdir");
        std::fs::write(dir.path().join("reports/m/a.png"), b"x").expect("write");
        assert!(data::inside(dir.path(), &["reports", "m"], "a.png").is_ok());
        assert!(matches!(
            data::inside(dir.path(), &["reports", ".."], "a.png"),
            Err(ServeError::Refused(_))
        ));
        // A link inside the warehouse that points out of it is refused too.
        #[cfg(unix)]
        {
            let outside = tempfile::tempdir().expect("dir");
            std::fs::write(outside.path().join("secret"), b"s").expect("write");
            std::os::unix::fs::symlink(
                outside.path().join("secret"),
                dir.path().join("reports/m/link.png"),
            )
            .expect("link");
            assert!(matches!(
                data::inside(dir.path(), &["reports", "m"], "link.png"),
                Err(ServeError::Refused(_))
            ));
        }
    }
}
