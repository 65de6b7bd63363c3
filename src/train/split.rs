//! The annotated sessions by role for a run: trained on, chosen on (`select_sessions`),
//! validated on (`val_sessions` or `val_session_ids`).

use super::{TrainConfig, TrainError};

/// Sessions by role: trained on, chosen on (`select_sessions`), validated on.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Split {
    pub train: Vec<String>,
    pub select: Vec<String>,
    pub val: Vec<String>,
}

/// Splits off the last `n` sessions for validation when more than `n` exist (otherwise none:
/// every session trains). Returns the held-out ones; `sessions` keeps the training ones.
pub fn held_out(sessions: &mut Vec<String>, n: usize) -> Vec<String> {
    if sessions.len() > n {
        sessions.split_off(sessions.len() - n)
    } else {
        vec![]
    }
}

/// The sessions of `sessions` by role under `cfg`: validation by `val_session_ids` when set
/// (each must be annotated), else the last `val_sessions`; then selection, the last
/// `select_sessions` of the rest; training, what remains (at least one session).
pub fn split(sessions: &[String], cfg: &TrainConfig) -> Result<Split, TrainError> {
    let (mut train, val) = if cfg.val_session_ids.is_empty() {
        let mut train = sessions.to_vec();
        let val = held_out(&mut train, cfg.val_sessions);
        (train, val)
    } else {
        if let Some(missing) = cfg.val_session_ids.iter().find(|v| !sessions.contains(v)) {
            return Err(TrainError::Usage(format!(
                "validation session {missing} is not annotated in this warehouse (see `sogm sessions`)"
            )));
        }
        let (val, train): (Vec<String>, Vec<String>) = sessions
            .iter()
            .cloned()
            .partition(|s| cfg.val_session_ids.contains(s));
        (train, val)
    };
    if train.is_empty() && !val.is_empty() {
        return Err(TrainError::Usage(
            "every annotated session is a validation session: nothing left to train on".into(),
        ));
    }
    let select = if cfg.select_sessions == 0 {
        vec![]
    } else if train.len() > cfg.select_sessions {
        train.split_off(train.len() - cfg.select_sessions)
    } else {
        return Err(TrainError::Usage(format!(
            "[train] select_sessions = {} leaves no session to train on ({} annotated besides \
             the {} validation ones): simulate or ingest more, or set select_sessions = 0",
            cfg.select_sessions,
            train.len(),
            val.len()
        )));
    };
    Ok(Split { train, select, val })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Validation comes off the end, selection off the end of the rest, and a split that would
    /// leave nothing to train on is refused with the setting to change.
    #[test]
    fn split_by_role() {
        let s: Vec<String> = ["a", "b", "c", "d"].map(String::from).to_vec();
        let cfg = TrainConfig {
            val_sessions: 1,
            select_sessions: 1,
            ..TrainConfig::default()
        };
        let r = split(&s, &cfg).expect("split");
        assert_eq!(
            (r.train, r.select, r.val),
            (s[..2].to_vec(), s[2..3].to_vec(), s[3..].to_vec())
        );
        let by_id = TrainConfig {
            val_session_ids: vec!["b".into()],
            ..cfg.clone()
        };
        let r = split(&s, &by_id).expect("split");
        assert_eq!(
            (r.train, r.select, r.val),
            (
                vec!["a".into(), "c".into()],
                vec!["d".into()],
                vec!["b".into()]
            )
        );
        let greedy = TrainConfig {
            select_sessions: 3,
            ..cfg
        };
        let err = split(&s, &greedy)
            .expect_err("nothing left to train on")
            .to_string();
        assert!(err.contains("select_sessions = 3"), "{err}");
        let none = split(&s, &TrainConfig::default()).expect("split");
        assert!(none.select.is_empty());
    }
}
