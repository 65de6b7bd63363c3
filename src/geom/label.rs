//! The point labels of annotation (paper section III-A) and their three encodings in one
//! place: the stored label id (the reference's `myhal_sym.yaml` ids, `labels.label`), the SOGM
//! channel a label is rasterised into, and the simulator's truth class each label stands for.

/// What annotation says a point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(i8)]
pub enum Label {
    /// Too few rays to tell.
    Uncertain = 0,
    Ground = 1,
    /// Seen in the same place in every session.
    Permanent = 2,
    /// Still during this session, absent or moved in another.
    Movable = 3,
    /// Moving during this session.
    Dynamic = 4,
}

impl Label {
    pub const ALL: [Label; 5] = [
        Label::Uncertain,
        Label::Ground,
        Label::Permanent,
        Label::Movable,
        Label::Dynamic,
    ];

    /// The stored id.
    pub const fn id(self) -> i8 {
        self as i8
    }

    pub fn from_id(id: i8) -> Option<Label> {
        Label::ALL.get(usize::try_from(id).ok()?).copied()
    }

    pub const fn name(self) -> &'static str {
        NAMES[self as usize]
    }

    /// The SOGM channel (permanent, movable, dynamic) of the label; ground and uncertain points
    /// are not rasterised.
    pub const fn channel(self) -> Option<usize> {
        match self {
            Label::Permanent => Some(0),
            Label::Movable => Some(1),
            Label::Dynamic => Some(2),
            Label::Ground | Label::Uncertain => None,
        }
    }

    /// The label a point of the simulator's truth class `c` should get (`sim::world::Class`,
    /// stored as `lidar_points.truth_class`): walls and fixed furniture are permanent, people
    /// dynamic, furniture drawn per session movable. None for a class that is not scored.
    pub const fn of_truth_class(c: i8) -> Option<Label> {
        match c {
            0 => Some(Label::Ground),
            1 | 2 => Some(Label::Permanent),
            3 => Some(Label::Dynamic),
            4 => Some(Label::Movable),
            _ => None,
        }
    }
}

/// Stored ids, for the per-point `i8` arrays the stages pass around.
pub const UNCERTAIN: i8 = Label::Uncertain.id();
pub const GROUND: i8 = Label::Ground.id();
pub const PERMANENT: i8 = Label::Permanent.id();
pub const MOVABLE: i8 = Label::Movable.id();
pub const DYNAMIC: i8 = Label::Dynamic.id();
/// Names by id, as reports and table columns spell them.
pub const NAMES: [&str; 5] = ["uncertain", "ground", "permanent", "movable", "dynamic"];

/// SOGM channel of a stored label id (`Label::channel`).
pub fn channel(id: i8) -> Option<usize> {
    Label::from_id(id).and_then(Label::channel)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_names_and_channels_round_trip() {
        for (k, l) in Label::ALL.into_iter().enumerate() {
            assert_eq!(l.id() as usize, k);
            assert_eq!(Label::from_id(l.id()), Some(l));
            assert_eq!(l.name(), NAMES[k]);
        }
        assert_eq!(Label::from_id(5), None);
        assert_eq!(Label::from_id(-1), None);
        let channels: Vec<Option<usize>> = (0..5).map(channel).collect();
        assert_eq!(channels, [None, None, Some(0), Some(1), Some(2)]);
    }
}
