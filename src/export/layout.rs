//! The Foxglove / Lichtblick layout written beside a session export (`<name>.layout.json`;
//! import it with Layouts, Import from file). Lichtblick reads Foxglove's layout format, so
//! one file serves both. It holds two panels side by side:
//!
//! - a 3D panel following the `map` frame: the labelled points coloured by their `label`
//!   field (colour map turbo: 0 uncertain, 4 dynamic at the two ends), the permanent map in
//!   flat grey, the session's movable points in purple, the merged prediction when the export has one (otherwise the cache's dynamic
//!   grid) and the tracker's people (cylinders and 1 s velocity arrows), the other grids
//!   present but hidden until ticked, and a 1 m grid on the floor;
//! - a raw-messages panel on `/tf`, where the SLAM pose of the frame shown can be read.
//!
//! The layout names only topics the export wrote (the end-to-end test checks it against the
//! file), so nothing in it shows as missing.

use serde_json::{Value, json};

/// The layout for an export that wrote `topics`.
pub fn layout(topics: &[String]) -> Value {
    let has = |t: &str| topics.iter().any(|x| x == t);
    let shown_grid = if has("/sogm/prediction/merged") {
        "/sogm/prediction/merged"
    } else {
        "/sogm/cache/dynamic"
    };
    let mut settings = serde_json::Map::new();
    for t in topics {
        let s = match t.as_str() {
            "/sogm/labelled_points" => json!({
                "visible": true, "colorField": "label", "colorMode": "colormap",
                "colorMap": "turbo", "pointSize": 3, "pointShape": "circle"
            }),
            "/sogm/permanent_map" => json!({
                "visible": true, "colorMode": "flat", "flatColor": "#9e9e9eff", "pointSize": 1.5
            }),
            "/tf" | "/tf_static" => continue,
            "/sogm/movable_points" => json!({
                "visible": true, "colorMode": "flat", "flatColor": "#963cc8ff", "pointSize": 2
            }),
            "/sogm/tracked_people" => json!({ "visible": true }),
            grid if grid.starts_with("/sogm/") => json!({ "visible": grid == shown_grid }),
            _ => continue,
        };
        settings.insert(t.clone(), s);
    }
    json!({
        "configById": {
            "3D!sogm": {
                "followTf": "map",
                "followMode": "follow-pose",
                "cameraState": {
                    "perspective": false, "distance": 30, "phi": 0, "thetaOffset": 0,
                    "target": [0, 0, 0], "targetOffset": [0, 0, 0],
                    "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.5, "far": 5000
                },
                "scene": {},
                "transforms": {},
                "topics": settings,
                "layers": {
                    "grid": {
                        "layerId": "foxglove.Grid", "visible": true, "frameId": "map",
                        "size": 40, "divisions": 40, "lineWidth": 1, "color": "#248eff40"
                    }
                },
                "publish": { "type": "point" },
                "imageMode": {}
            },
            "RawMessages!sogm": { "topicPath": "/tf", "diffEnabled": false, "expansion": "all" }
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": { "speed": 1 },
        "layout": {
            "direction": "row", "first": "3D!sogm", "second": "RawMessages!sogm",
            "splitPercentage": 75
        }
    })
}
