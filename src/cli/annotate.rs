//! `r2rgen annotate`: propose annotation.json from the gripper and the
//! object poses, print it for a person to confirm or edit, write it, check it.

use std::path::PathBuf;

use anyhow::anyhow;
use clap::Args;
use r2rgen::source::annotate::{ProposeOptions, propose};
use r2rgen::source::{Annotation, Bundle, SegmentKind};

use super::{print_json, user};

#[derive(Args)]
pub struct AnnotateArgs {
    /// The bundle (with its objects: r2rgen import object).
    bundle: PathBuf,
    /// Write the proposal as the bundle's annotation.json (refused if it
    /// exists, unless --force).
    #[arg(long)]
    write: bool,
    /// Replace an existing annotation.json with --write.
    #[arg(long, requires = "write")]
    force: bool,
    /// Write the proposal to this file instead, to edit and copy in.
    #[arg(long, conflicts_with = "write")]
    out: Option<PathBuf>,
    /// Least total gripper width change that is a close or an open (m).
    #[arg(long, default_value_t = ProposeOptions::default().width_step_m)]
    width_step: f64,
    /// The tool centre within this of its pose at a close or open is in that skill (m).
    #[arg(long, default_value_t = ProposeOptions::default().near_m)]
    near: f64,
    /// An object moved at least this far with the gripper is carried (m).
    #[arg(long, default_value_t = ProposeOptions::default().moved_m)]
    moved: f64,
    /// Objects this near each other at a release are in contact (m).
    #[arg(long, default_value_t = ProposeOptions::default().contact_m)]
    contact: f64,
}

/// One line per segment: frames, type, target, hands.
fn table(a: &Annotation) -> String {
    let mut s = String::new();
    for (seg, (first, last)) in a.annotations.iter().zip(a.ranges()) {
        let kind = match seg.kind {
            SegmentKind::Skill => "skill ",
            SegmentKind::Motion => "motion",
        };
        let mut line = format!("  frames {first:>4} ..{last:>4}  {kind}");
        if !seg.target.is_empty() {
            line.push_str(&format!("  target {:?}", seg.target));
        }
        for (name, h) in [
            ("hand", &seg.hand),
            ("left_hand", &seg.left_hand),
            ("right_hand", &seg.right_hand),
        ] {
            if !h.is_empty() {
                line.push_str(&format!("  {name} {h:?}"));
            }
        }
        s.push_str(&line);
        s.push('\n');
    }
    s
}

pub fn annotate(a: &AnnotateArgs) -> anyhow::Result<()> {
    for (flag, v) in [
        ("--width-step", a.width_step),
        ("--near", a.near),
        ("--moved", a.moved),
        ("--contact", a.contact),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(user(anyhow!(
                "{flag} {v}: give a positive length in metres"
            )));
        }
    }
    let opts = ProposeOptions {
        width_step_m: a.width_step,
        near_m: a.near,
        moved_m: a.moved,
        contact_m: a.contact,
        ..ProposeOptions::default()
    };
    let draft = Bundle::read_draft(&a.bundle).map_err(user)?;
    let b = &draft.bundle;
    if b.objects.is_empty() {
        return Err(user(anyhow!(
            "{}: no objects yet: add each with r2rgen import object (the proposal follows the objects' poses)",
            a.bundle.display()
        )));
    }
    let p = propose(b, &opts).map_err(|w| user(anyhow!("{}: {w}", a.bundle.display())))?;
    let n = b.frame_count();
    p.annotation
        .validate(n)
        .map_err(|w| anyhow!("the proposal is not a valid annotation ({w}); please report this"))?;
    eprintln!("events (frame, arm, what, object, the skill's frames around it):");
    for e in &p.events {
        eprintln!(
            "  {:>4}  {:<6} {:<5}  {}  frames {}..{}",
            e.frame,
            e.arm,
            e.kind,
            e.object
                .map_or("nothing that moved with it".into(), |o| format!(
                    "object {o}"
                )),
            e.skill.0,
            e.skill.1
        );
    }
    eprintln!("proposed segments ({n} frames):\n{}", table(&p.annotation));
    let existing = draft.complete.then(|| b.annotation.clone());
    if let Some(ex) = &existing {
        if *ex == p.annotation {
            eprintln!("annotation.json says the same.");
        } else {
            eprintln!("annotation.json (valid) says instead:\n{}", table(ex));
        }
    }
    let text = format!("{}\n", serde_json::to_string_pretty(&p.annotation)?);
    let mut wrote = None;
    if a.write {
        let path = a.bundle.join("annotation.json");
        if existing.is_some() && !a.force {
            return Err(user(anyhow!(
                "{}: exists; pass --force to replace it with the proposal",
                path.display()
            )));
        }
        r2rgen::fsutil::write_atomic(&path, text.as_bytes())
            .map_err(|e| user(anyhow!("{}: {e}", path.display())))?;
        // read back exactly as generate will
        Bundle::read(&a.bundle).map_err(user)?;
        eprintln!(
            "wrote {}; check it with r2rgen inspect {} --png DIR",
            path.display(),
            a.bundle.display()
        );
        wrote = Some(path);
    } else if let Some(out) = &a.out {
        r2rgen::fsutil::write_atomic(out, text.as_bytes())
            .map_err(|e| user(anyhow!("{}: {e}", out.display())))?;
        eprintln!(
            "wrote {}: edit it, then copy it to {}/annotation.json",
            out.display(),
            a.bundle.display()
        );
        wrote = Some(out.clone());
    } else {
        eprintln!(
            "(nothing written: --write makes it the bundle's annotation.json, --out FILE writes it elsewhere to edit)"
        );
    }
    print_json(&serde_json::json!({
        "bundle": a.bundle, "frames": n, "options": opts, "events": p.events,
        "proposal": p.annotation, "existing": existing,
        "agrees": existing.as_ref().map(|e| *e == p.annotation), "wrote": wrote,
    }))
}
