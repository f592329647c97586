//! The Foxglove SDK's typed messages of a step: the camera and goal images
//! (`foxglove.RawImage`, rgb8), keypoints and matches drawn as `foxglove.ImageAnnotations`,
//! and the simulator's pose (`foxglove.PoseInFrame`). Built on the writer thread (never on
//! the loop thread) and shared by the MCAP file (`writer`) and the live server (`live`).

use crate::writer::{Pose2, StepSlot};
use foxglove::schemas::{
    points_annotation, Color, ImageAnnotations, Point2, PointsAnnotation, Pose, PoseInFrame,
    Quaternion, RawImage, TextAnnotation, Timestamp, Vector3,
};
use runtime::msg::Frame;

/// Foxglove timestamp of UNIX nanoseconds.
pub(crate) fn ts(unix_ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        (unix_ns / 1_000_000_000) as u32,
        (unix_ns % 1_000_000_000) as u32,
    ))
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn points(
    t: Option<Timestamp>,
    kind: points_annotation::Type,
    pts: Vec<Point2>,
    c: (f64, f64, f64),
    thickness: f64,
) -> PointsAnnotation {
    PointsAnnotation {
        timestamp: t,
        r#type: kind as i32,
        points: pts,
        outline_color: color(c.0, c.1, c.2, 1.0),
        outline_colors: vec![],
        fill_color: color(c.0, c.1, c.2, 1.0),
        thickness,
        metadata: vec![],
    }
}

const KEYPOINT: (f64, f64, f64) = (1.0, 0.85, 0.1);
const MATCH: (f64, f64, f64) = (0.1, 1.0, 0.3);

fn p2(x: f32, y: f32) -> Point2 {
    Point2 {
        x: x as f64,
        y: y as f64,
    }
}

/// `foxglove.RawImage` of an rgb8 frame (the pixels copied as they are: lossless).
pub(crate) fn image(f: &Frame, frame_id: &str, unix_ns: u64) -> RawImage {
    RawImage {
        timestamp: ts(unix_ns),
        frame_id: frame_id.into(),
        width: f.width,
        height: f.height,
        encoding: "rgb8".into(),
        step: f.width * 3,
        data: foxglove::bytes::Bytes::copy_from_slice(&f.rgb),
    }
}

/// The goal's keypoints (known at step 0 of an episode) on the goal image.
pub(crate) fn goal_annotations(s: &StepSlot, unix_ns: u64) -> ImageAnnotations {
    let kps = s.goal_keypoints.iter().map(|k| p2(k[0], k[1])).collect();
    ImageAnnotations {
        timestamp: ts(unix_ns),
        points: vec![points(
            ts(unix_ns),
            points_annotation::Type::Points,
            kps,
            KEYPOINT,
            3.0,
        )],
        ..Default::default()
    }
}

/// The step's keypoints (points), its matches (a line list: observation to goal position)
/// and a caption, on the camera image.
pub(crate) fn camera_annotations(s: &StepSlot, unix_ns: u64) -> ImageAnnotations {
    let (ep, step) = (s.episode, s.record.step);
    let kps = s.keypoints.iter().map(|k| p2(k[0], k[1])).collect();
    let lines = s
        .matches
        .iter()
        .flat_map(|m| [p2(m[0], m[1]), p2(m[2], m[3])])
        .collect();
    ImageAnnotations {
        timestamp: ts(unix_ns),
        circles: vec![],
        points: vec![
            points(
                ts(unix_ns),
                points_annotation::Type::Points,
                kps,
                KEYPOINT,
                3.0,
            ),
            points(
                ts(unix_ns),
                points_annotation::Type::LineList,
                lines,
                MATCH,
                1.0,
            ),
        ],
        texts: vec![TextAnnotation {
            timestamp: ts(unix_ns),
            position: Some(Point2 { x: 2.0, y: 10.0 }),
            text: format!(
                "ep {ep} step {step}  n_match {}  w_global {:.2}",
                s.record.n_match, s.record.w_global
            ),
            font_size: 9.0,
            text_color: color(1.0, 1.0, 1.0, 1.0),
            background_color: color(0.0, 0.0, 0.0, 0.6),
            metadata: vec![],
        }],
        metadata: vec![],
    }
}

/// The simulator's planar pose in frame `map` (yaw about +z).
pub(crate) fn pose(p: Pose2, unix_ns: u64) -> PoseInFrame {
    let (half_s, half_c) = (p.yaw / 2.0).sin_cos();
    PoseInFrame {
        timestamp: ts(unix_ns),
        frame_id: "map".into(),
        pose: Some(Pose {
            position: Some(Vector3 {
                x: p.x,
                y: p.y,
                z: 0.0,
            }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: half_s,
                w: half_c,
            }),
        }),
    }
}
