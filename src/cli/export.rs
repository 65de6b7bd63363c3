//! `sogm export`: an annotated session, or with `--raw` a slice of a log, as MCAP (`export`);
//! `sogm serve`: the read-only dashboard (`serve`).

use super::{Ctx, Outcome, emit};
use std::path::PathBuf;

/// Examples: `sogm export 7912931d --from 5s --to 15s --out session.mcap` (labelled frames,
/// poses, permanent map); `sogm export --raw logs/default/office-mixed-s1-000.mcap --from 5s
/// --to 15s --topics /velodyne_points,/tf,/tf_static,/odom --out slice.mcap`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An annotated session (id or prefix); with --raw, the log to slice (MCAP, ROS 1 bag or
    /// ROS 2 db3).
    input: String,
    /// Copy the log's own messages and schemas instead of exporting what sogm made of it.
    #[arg(long)]
    raw: bool,
    /// A model (folder, alias or id) whose predicted SOGMs the session export adds.
    #[arg(long)]
    model: Option<String>,
    /// Pipeline file whose [sogm] section configures the frames and grids (the
    /// defaults otherwise).
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Start of the slice after the log's first message, e.g. 5s, 1.5m or 500ms.
    #[arg(long)]
    from: Option<String>,
    /// End of the slice (exclusive) after the log's first message.
    #[arg(long)]
    to: Option<String>,
    /// Topics to keep, comma-separated; all by default. With --raw, the log's topics
    /// (/tf_static is kept whole); otherwise the export's own (an unknown one lists them).
    #[arg(long, value_delimiter = ',')]
    topics: Vec<String>,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let secs = |s: &Option<String>| {
        s.as_deref()
            .map(super::simulate::parse_duration)
            .transpose()
    };
    if !a.raw {
        let p = crate::pipeline::Pipeline::load_or_default(a.pipeline.as_deref())?;
        let wh = crate::warehouse::Warehouse::open(&ctx.warehouse)?;
        let session = crate::annotate::annotated_session(&wh, Some(&a.input), false)?;
        let model = a
            .model
            .as_deref()
            .map(|m| super::annotate::resolve_model(&ctx.warehouse, m))
            .transpose()?;
        let r = crate::export::export_session(
            &wh,
            &session,
            &crate::export::Settings {
                sogm: &p.sogm,
                risk: &p.risk,
                tracker: &p.tracker,
            },
            &a.out,
            &crate::export::Selection {
                from_s: secs(&a.from)?,
                to_s: secs(&a.to)?,
                topics: &a.topics,
            },
            model.as_deref(),
        )?;
        emit(ctx, &serde_json::to_value(&r)?, || {
            format!(
                "session {}: {} frames ({} points, {} predicted) and the permanent map ({} points) to {}\nlabels: {:?}",
                &r.session[..8.min(r.session.len())],
                r.frames,
                r.points,
                r.predictions,
                r.permanent_points,
                r.out,
                r.labels
            )
        });
        return Ok(Outcome::Ok);
    }
    anyhow::ensure!(
        a.model.is_none(),
        "--model adds predictions to a session export: it does not apply to --raw"
    );
    let slice = crate::export::Slice {
        from_s: secs(&a.from)?,
        to_s: secs(&a.to)?,
        topics: a.topics,
    };
    let r = crate::export::slice_raw(std::path::Path::new(&a.input), &a.out, &slice)?;
    emit(ctx, &serde_json::to_value(&r)?, || {
        let mut s = format!(
            "{}: {} of {} messages to {}\n",
            r.input, r.messages_out, r.messages_in, r.out
        );
        for (t, n) in &r.per_topic {
            s += &format!("  {t:<32} {n}\n");
        }
        for e in &r.errors {
            s += &format!("  skipped damage: {e}\n");
        }
        s
    });
    Ok(if r.errors.is_empty() {
        Outcome::Ok
    } else {
        Outcome::DataLoss
    })
}

/// Example: `sogm serve` (then open http://127.0.0.1:8700), `sogm serve --port 0 --json`
/// (prints `{"url": ...}` once listening on a free port).
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// Port to listen on (0: any free one).
    #[arg(long, default_value_t = 8700)]
    port: u16,
    /// Address to bind; the default serves this machine only. The dashboard has no login:
    /// bind another address only on a network you trust.
    #[arg(long, default_value = "127.0.0.1")]
    bind: std::net::IpAddr,
    /// Pipeline file whose [sogm] section configures exports and predictions.
    #[arg(long)]
    pipeline: Option<PathBuf>,
}

pub(crate) fn serve(ctx: &Ctx, a: ServeArgs) -> anyhow::Result<Outcome> {
    let p = crate::pipeline::Pipeline::load_or_default(a.pipeline.as_deref())?;
    let opts = crate::serve::ServeOptions {
        addr: std::net::SocketAddr::new(a.bind, a.port),
        sogm: p.sogm,
        risk: p.risk,
        tracker: p.tracker,
    };
    crate::serve::serve(&ctx.warehouse, &opts, |addr| {
        let url = format!("http://{addr}");
        // Printed once listening, so a script can wait for the line and then connect.
        emit(ctx, &serde_json::json!({ "url": url }), || {
            format!(
                "serving {} at {url} (read-only; Ctrl-C stops)",
                ctx.warehouse.display()
            )
        });
        use std::io::Write;
        let _ = std::io::stdout().flush();
    })?;
    Ok(Outcome::Ok)
}
