//! A source demonstration: the bundle on disk (setup, annotation, MCAP
//! recordings, object templates and per-frame poses, masks, empty-scene
//! scan), its writer and its validating reader.

pub mod annotate;
pub mod annotation;
pub mod bundle;
pub mod check;
pub mod cloud;
pub mod image;
pub mod objects;
pub mod rosbag;
pub mod setup;

pub use annotation::{Annotation, Segment, SegmentKind};
pub use bundle::{
    ArmFrame, Bundle, DraftBundle, EmptyScene, Frame, ObjectTrack, Recording, ScanArm, ScanCamera,
    ScanView, bundle_rig, median_depth, read_pose_file, recorded_missing, recording_name, rig_copy,
    robot_field, scan_view_dir,
};
pub use setup::{BaseSection, CameraSection, CameraSetup, Setup, iso_from_rows, rows_from_iso};

use std::path::PathBuf;

/// Errors reading or writing a source bundle: one line naming the file, the
/// field and, where it applies, the frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
    /// A field is missing, malformed or inconsistent.
    #[error("{path}: {field}{}: {what}", frame.map(|f| format!(" (frame {f})")).unwrap_or_default())]
    Field {
        /// The file.
        path: PathBuf,
        /// The field or topic.
        field: String,
        /// The frame, when the problem is in one.
        frame: Option<usize>,
        /// What is wrong.
        what: String,
    },
}
