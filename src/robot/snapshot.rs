//! A self-contained copy of a rig that is not built in: its `rig.toml`, the
//! URDFs it names, the meshes those reference and its camera-profile files,
//! with every path rewritten to point inside the copy. A bundle keeps one
//! under `rig/` (its `setup.toml` then says `robot = "rig/rig.toml"`), so it
//! stays readable when the user's rig directory moves or changes.
//!
//! Layout of a copy (paths relative to its directory):
//!
//! ```text
//! rig.toml              the rig file, URDF and profile fields rewritten
//! NAME.urdf             each URDF once, mesh filenames rewritten to meshes/…
//! meshes/NAME           each mesh file once (STL, OBJ, DAE as they were)
//! profiles/NAME.toml    each camera profile that is not built in
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{Rig, RobotError, RobotModel, VisualShape, resolve_mesh_path};

/// The directory of a bundle that holds its rig copy.
pub const SNAPSHOT_DIR: &str = "rig";
/// `setup.toml` `robot` of a bundle whose rig is a copy.
pub const SNAPSHOT_RIG: &str = "rig/rig.toml";
/// Most files a copy may hold (rig file, URDFs, meshes, profiles).
const MAX_FILES: usize = 512;

/// More files than a copy may hold.
fn too_many(files: usize) -> bool {
    files > MAX_FILES
}

/// A rig's files, self-contained: relative path → bytes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RigSnapshot {
    /// `rig.toml`, `NAME.urdf`, `meshes/NAME`, `profiles/NAME.toml` → contents.
    pub files: BTreeMap<String, Vec<u8>>,
}

fn base_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".into())
}

/// A name in `dir` for `want` not yet in `files`: `want`, else `K_want`.
fn unique(files: &BTreeMap<String, Vec<u8>>, dir: &str, want: &str) -> String {
    let join = |n: &str| {
        if dir.is_empty() {
            n.to_string()
        } else {
            format!("{dir}/{n}")
        }
    };
    let mut name = join(want);
    let mut k = 1;
    while files.contains_key(&name) || name == "rig.toml" {
        name = join(&format!("{k}_{want}"));
        k += 1;
    }
    name
}

/// Replaces the attribute value `from` (quoted either way) by `to` in XML
/// text; returns how many were replaced.
fn replace_attribute(text: &mut String, from: &str, to: &str) -> usize {
    let mut n = 0;
    for q in ['"', '\''] {
        let (a, b) = (format!("{q}{from}{q}"), format!("{q}{to}{q}"));
        n += text.matches(&a).count();
        *text = text.replace(&a, &b);
    }
    n
}

/// What of a model a copy must keep: joints, links, visuals (mesh names aside).
fn model_fingerprint(m: &RobotModel) -> String {
    let mut s = format!("{:?}|{:?}", m.joints, m.variables);
    for l in &m.links {
        s.push_str(&format!("|{}:{:?}", l.name, l.parent_joint));
        for v in &l.visuals {
            let shape = match &v.shape {
                VisualShape::Mesh { scale, .. } => format!("mesh{scale:?}"),
                other => format!("{other:?}"),
            };
            s.push_str(&format!(";{:?}{:?}{shape}", v.link_from_visual, v.rgba));
        }
    }
    s
}

/// What of a rig a copy must keep: every model, mount, camera and limit.
fn rig_fingerprint(r: &Rig) -> String {
    let mut s = format!("{}|{:?}", r.name, r.lift);
    if let Some(b) = &r.base_model {
        s.push_str(&model_fingerprint(b));
    }
    for a in &r.arms {
        s.push_str(&format!(
            "|{}|{}|{:?}|{:?}|{:?}|{}|{:?}|{:?}",
            a.name,
            model_fingerprint(&a.model),
            a.chain,
            a.ik,
            a.gripper,
            a.on_lift,
            a.mobile_base_from_base,
            a.home
        ));
    }
    for c in &r.cameras {
        s.push_str(&format!("|{}|{:?}|{:?}", c.name, c.attach, c.profile));
    }
    s
}

impl Rig {
    /// A self-contained copy of this rig's files (a built-in rig's from
    /// the binary: what `robot export` writes to start a rig of one's own
    /// from). The copy is loaded back and checked to describe the same
    /// rig, every mesh in it.
    pub fn snapshot(&self) -> Result<RigSnapshot, RobotError> {
        let err = |what: String| RobotError::Description {
            path: self.source.clone(),
            what,
        };
        let builtin = self.builtin;
        let read = |p: &Path| {
            if builtin {
                return super::rig::builtin_file(p)
                    .map(|t| t.as_bytes().to_vec())
                    .ok_or_else(|| RobotError::Io {
                        path: p.into(),
                        error: std::io::Error::new(
                            std::io::ErrorKind::NotFound,
                            "not a built-in file",
                        ),
                    });
            }
            crate::fsutil::read_regular(p, crate::fsutil::MAX_FILE_BYTES).map_err(|error| {
                RobotError::Io {
                    path: p.into(),
                    error,
                }
            })
        };
        let text =
            String::from_utf8(read(&self.source)?).map_err(|_| err("not UTF-8 text".into()))?;
        let mut table: toml::Table = text.parse().map_err(|e| err(format!("{e}")))?;
        let dir = self
            .source
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let mut files: BTreeMap<String, Vec<u8>> = BTreeMap::new();
        // source path → name in the copy, so a file used twice is kept once
        let mut stored: BTreeMap<PathBuf, String> = BTreeMap::new();
        let mut copy_urdf = |rel: &str,
                             model: &RobotModel,
                             files: &mut BTreeMap<String, Vec<u8>>|
         -> Result<String, RobotError> {
            let p = dir.join(rel);
            if let Some(name) = stored.get(&p) {
                return Ok(name.clone());
            }
            let mut urdf = String::from_utf8(read(&p)?).map_err(|_| RobotError::Description {
                path: p.clone(),
                what: "not UTF-8 text".into(),
            })?;
            let urdf_dir = p.parent().map(Path::to_path_buf).unwrap_or_default();
            let mut done: Vec<&str> = Vec::new();
            for link in &model.links {
                for v in &link.visuals {
                    let VisualShape::Mesh { filename, .. } = &v.shape else {
                        continue;
                    };
                    if done.contains(&filename.as_str()) {
                        continue;
                    }
                    done.push(filename);
                    let merr = |what: String| RobotError::Mesh {
                        urdf: p.clone(),
                        link: link.name.clone(),
                        filename: filename.clone(),
                        what,
                    };
                    let mesh =
                        resolve_mesh_path(filename, &urdf_dir, &self.search_path).map_err(merr)?;
                    let name = match stored.get(&mesh) {
                        Some(n) => n.clone(),
                        None => {
                            let n = unique(files, "meshes", &base_name(&mesh));
                            files.insert(n.clone(), read(&mesh)?);
                            stored.insert(mesh.clone(), n.clone());
                            n
                        }
                    };
                    if replace_attribute(&mut urdf, filename, &name) == 0 {
                        return Err(merr(
                            "the filename is not written verbatim in the URDF (XML entities?): cannot rewrite it for the copy".into(),
                        ));
                    }
                }
            }
            let name = unique(files, "", &base_name(&p));
            files.insert(name.clone(), urdf.into_bytes());
            stored.insert(p, name.clone());
            Ok(name)
        };
        // (as written, in the copy): the original text with these values
        // replaced keeps its comments, when it parses to the same table
        let mut renamed: Vec<(String, String)> = Vec::new();
        let field_str =
            |t: &toml::Table, k: &str| t.get(k).and_then(|v| v.as_str()).map(String::from);
        if let (Some(rel), Some(model)) = (field_str(&table, "base_urdf"), &self.base_model) {
            let name = copy_urdf(&rel, model, &mut files)?;
            renamed.push((rel, name.clone()));
            table.insert("base_urdf".into(), name.into());
        }
        if let Some(arms) = table.get_mut("arms").and_then(|a| a.as_array_mut()) {
            for (a, arm) in arms.iter_mut().zip(&self.arms) {
                let Some(t) = a.as_table_mut() else { continue };
                if let Some(rel) = field_str(t, "urdf") {
                    let name = copy_urdf(&rel, &arm.model, &mut files)?;
                    renamed.push((rel, name.clone()));
                    t.insert("urdf".into(), name.into());
                }
            }
        }
        if let Some(cams) = table.get_mut("cameras").and_then(|a| a.as_array_mut()) {
            for c in cams.iter_mut() {
                let Some(t) = c.as_table_mut() else { continue };
                let Some(rel) = field_str(t, "profile") else {
                    continue;
                };
                if crate::camera::builtin_profile(&rel).is_ok() {
                    continue;
                }
                let p = dir.join(&rel);
                let name = match stored.get(&p) {
                    Some(n) => n.clone(),
                    None => {
                        let n = unique(&files, "profiles", &base_name(&p));
                        files.insert(n.clone(), read(&p)?);
                        stored.insert(p, n.clone());
                        n
                    }
                };
                renamed.push((rel, name.clone()));
                t.insert("profile".into(), name.into());
            }
        }
        let mut kept = text.clone();
        for (from, to) in &renamed {
            kept = kept.replace(&format!("\"{from}\""), &format!("\"{to}\""));
        }
        let body = if kept.parse::<toml::Table>().ok().as_ref() == Some(&table) {
            kept
        } else {
            toml::to_string(&table).map_err(|e| err(e.to_string()))?
        };
        let origin = if builtin {
            format!("the built-in rig {}", self.name)
        } else {
            std::fs::canonicalize(&self.source)
                .unwrap_or_else(|_| self.source.clone())
                .display()
                .to_string()
        };
        let header = format!(
            "# A copy of {origin} made by r2rgen {}: its URDFs, meshes and camera\n# profiles are the files beside it. `name` says which robot it is (tasks,\n# backends and drivers match on it): keep it when you move a camera.\n",
            env!("CARGO_PKG_VERSION")
        );
        files.insert("rig.toml".into(), format!("{header}{body}").into_bytes());
        if too_many(files.len()) {
            return Err(err(format!(
                "{} files to copy: more than a bundle keeps ({MAX_FILES})",
                files.len()
            )));
        }
        let snap = RigSnapshot { files };
        let copy = snap.load(Path::new(SNAPSHOT_DIR))?;
        if rig_fingerprint(&copy) != rig_fingerprint(self) {
            return Err(err(
                "its copy does not load as the same rig (a file changed while it was copied?)"
                    .into(),
            ));
        }
        Ok(snap)
    }
}

impl RigSnapshot {
    /// Loads the copy from memory as if it lay in `dir` (errors name paths
    /// under `dir`), and checks that every mesh its URDFs name is in it.
    pub fn load(&self, dir: &Path) -> Result<Rig, RobotError> {
        let rel = |p: &Path| -> Option<String> {
            let r = p.strip_prefix(dir).ok()?;
            Some(r.to_string_lossy().replace('\\', "/"))
        };
        let read = |p: &Path| -> std::io::Result<String> {
            let bytes = rel(p).and_then(|r| self.files.get(&r)).ok_or_else(|| {
                std::io::Error::new(std::io::ErrorKind::NotFound, "not in the rig copy")
            })?;
            String::from_utf8(bytes.clone())
                .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
        };
        let rig = Rig::load_with(&dir.join("rig.toml"), &[], &read)?;
        let models = rig
            .base_model
            .iter()
            .chain(rig.arms.iter().map(|a| &a.model));
        for m in models {
            let urdf_dir = m.source.parent().map(Path::to_path_buf).unwrap_or_default();
            for link in &m.links {
                for v in &link.visuals {
                    if let VisualShape::Mesh { filename, .. } = &v.shape {
                        let inside = crate::fsutil::stays_inside(filename)
                            && rel(&urdf_dir.join(filename))
                                .is_some_and(|r| self.files.contains_key(&r));
                        if !inside {
                            return Err(RobotError::Mesh {
                                urdf: m.source.clone(),
                                link: link.name.clone(),
                                filename: filename.clone(),
                                what: "not a file of the rig copy".into(),
                            });
                        }
                    }
                }
            }
        }
        Ok(rig)
    }

    /// Writes the files into `dir` (created; subdirectories as needed).
    pub fn write_into(&self, dir: &Path) -> std::io::Result<()> {
        for (rel, bytes) in &self.files {
            if !crate::fsutil::stays_inside(rel) {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!("{rel}: not a relative path inside the copy"),
                ));
            }
            let p = dir.join(rel);
            if let Some(parent) = p.parent() {
                std::fs::create_dir_all(parent)?;
            }
            std::fs::write(&p, bytes)?;
        }
        Ok(())
    }

    /// Reads the copy in `dir` (regular files, at most two levels deep).
    pub fn read_dir(dir: &Path) -> Result<Self, RobotError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |error| RobotError::Io { path, error }
        };
        let mut files = BTreeMap::new();
        let mut stack = vec![(dir.to_path_buf(), String::new(), 0)];
        while let Some((d, prefix, depth)) = stack.pop() {
            for e in std::fs::read_dir(&d).map_err(io(&d))? {
                let e = e.map_err(io(&d))?;
                let name = e.file_name().to_string_lossy().into_owned();
                let rel = format!("{prefix}{name}");
                let p = e.path();
                let kind = e.file_type().map_err(io(&p))?;
                if kind.is_dir() && depth < 1 {
                    stack.push((p, format!("{rel}/"), depth + 1));
                } else if kind.is_file() {
                    let bytes = crate::fsutil::read_regular(&p, crate::fsutil::MAX_FILE_BYTES)
                        .map_err(io(&p))?;
                    files.insert(rel, bytes);
                } else {
                    return Err(RobotError::Description {
                        path: p,
                        what: "a rig copy holds only regular files, one directory level deep"
                            .into(),
                    });
                }
                if too_many(files.len()) {
                    return Err(RobotError::Description {
                        path: dir.into(),
                        what: format!("more than {MAX_FILES} files"),
                    });
                }
            }
        }
        Ok(Self { files })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in UR5e's files written out as a user's rig directory,
    /// with a mesh and a profile file of its own.
    fn user_rig(dir: &Path) -> PathBuf {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        for f in ["rig.toml", "ur5e_wsg50.urdf", "mobile_base.urdf"] {
            std::fs::copy(root.join("robots/ur5e").join(f), dir.join(f)).unwrap();
        }
        std::fs::create_dir_all(dir.join("cams")).unwrap();
        std::fs::copy(
            root.join("configs/cameras/femto_bolt_nfov.toml"),
            dir.join("cams/mast.toml"),
        )
        .unwrap();
        let rig = std::fs::read_to_string(dir.join("rig.toml")).unwrap();
        let rig = rig.replacen(
            "profile = \"femto_bolt_nfov\"",
            "profile = \"cams/mast.toml\"",
            1,
        );
        std::fs::write(dir.join("rig.toml"), rig).unwrap();
        // a mesh beside the base's URDF: a tetrahedron as ASCII STL on the base link
        std::fs::create_dir_all(dir.join("parts")).unwrap();
        let stl = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 0.1 0 0\nvertex 0 0.1 0\nendloop\nendfacet\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 0 0.1 0\nvertex 0 0 0.1\nendloop\nendfacet\nendsolid t\n";
        std::fs::write(dir.join("parts/tag.stl"), stl).unwrap();
        let base = std::fs::read_to_string(dir.join("mobile_base.urdf")).unwrap();
        let at = base.find("</link>").unwrap();
        let visual = "<visual><origin xyz=\"0 0 1\" rpy=\"0 0 0\"/><geometry><mesh filename=\"parts/tag.stl\"/></geometry></visual>";
        let base = format!("{}{visual}{}", &base[..at], &base[at..]);
        std::fs::write(dir.join("mobile_base.urdf"), base).unwrap();
        dir.join("rig.toml")
    }

    #[test]
    fn a_copy_is_self_contained_and_loads_as_the_same_rig_after_the_original_is_gone() {
        let tmp = tempfile::tempdir().unwrap();
        let src = tmp.path().join("myrig");
        std::fs::create_dir_all(&src).unwrap();
        let rig = Rig::load(&user_rig(&src), &[]).unwrap();
        let snap = rig.snapshot().unwrap();
        let names: Vec<&str> = snap.files.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "meshes/tag.stl",
                "mobile_base.urdf",
                "profiles/mast.toml",
                "rig.toml",
                "ur5e_wsg50.urdf"
            ]
        );
        let base = String::from_utf8(snap.files["mobile_base.urdf"].clone()).unwrap();
        assert!(base.contains("filename=\"meshes/tag.stl\""), "{base}");
        assert!(!base.contains("parts/tag.stl"));
        let out = tmp.path().join("bundle/rig");
        snap.write_into(&out).unwrap();
        std::fs::remove_dir_all(&src).unwrap();
        let back = Rig::load(&out.join("rig.toml"), &[]).unwrap();
        assert_eq!(rig_fingerprint(&back), rig_fingerprint(&rig));
        assert!(!back.builtin);
        // the mesh resolves inside the copy and samples as the original did
        let meshes = back
            .base_model
            .as_ref()
            .unwrap()
            .visual_meshes(&[])
            .unwrap();
        let tris: usize = meshes
            .iter()
            .flatten()
            .map(|(m, _)| m.triangles.len())
            .sum();
        assert!(tris >= 2, "{tris} triangles");
        assert_eq!(RigSnapshot::read_dir(&out).unwrap(), snap);
        // a copy is one directory level deep; deeper is not a copy r2rgen wrote
        std::fs::create_dir_all(out.join("meshes/deeper")).unwrap();
        std::fs::write(out.join("meshes/deeper/x.stl"), b"solid x\nendsolid x\n").unwrap();
        let e = RigSnapshot::read_dir(&out).unwrap_err().to_string();
        assert!(
            e.contains("deeper") && e.contains("one directory level deep"),
            "{e}"
        );
        std::fs::remove_dir_all(out.join("meshes/deeper")).unwrap();
        // what the copy says of the mast camera is the user's profile file
        let cam = back.camera_index("exterior").unwrap();
        assert_eq!(back.cameras[cam].profile, rig.cameras[cam].profile);
    }

    #[test]
    fn fingerprints_tell_rigs_apart_and_copies_keep_comments() {
        let tmp = tempfile::tempdir().unwrap();
        let path = user_rig(tmp.path());
        let rig = Rig::load(&path, &[]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let edit = |from: &str, to: &str| {
            assert!(text.contains(from), "{from}");
            std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
            let r = Rig::load(&path, &[]).unwrap();
            std::fs::write(&path, &text).unwrap();
            r
        };
        let base = rig_fingerprint(&rig);
        for (from, to) in [
            ("xyz = [-0.30, -0.40, 1.55]", "xyz = [-0.30, -0.40, 1.56]"),
            ("-1.5448675662468625", "-1.5"),
            ("max_width = 0.11", "max_width = 0.1"),
        ] {
            assert_ne!(rig_fingerprint(&edit(from, to)), base, "{to}");
        }
        // a visual moved in a URDF changes the model's fingerprint; a mesh renamed alone does not
        let urdf = tmp.path().join("mobile_base.urdf");
        let u = std::fs::read_to_string(&urdf).unwrap();
        std::fs::write(
            &urdf,
            u.replace("<origin xyz=\"0 0 1\"", "<origin xyz=\"0 0 1.1\""),
        )
        .unwrap();
        let moved = Rig::load(&path, &[]).unwrap();
        assert_ne!(
            model_fingerprint(moved.base_model.as_ref().unwrap()),
            model_fingerprint(rig.base_model.as_ref().unwrap())
        );
        std::fs::copy(
            tmp.path().join("parts/tag.stl"),
            tmp.path().join("parts/other.stl"),
        )
        .unwrap();
        std::fs::write(&urdf, u.replace("parts/tag.stl", "parts/other.stl")).unwrap();
        let renamed = Rig::load(&path, &[]).unwrap();
        assert_eq!(rig_fingerprint(&renamed), base);
        // the copy of a rig file is its text with the paths replaced: comments stay
        let snap = renamed.snapshot().unwrap();
        let copy = String::from_utf8(snap.files["rig.toml"].clone()).unwrap();
        assert!(copy.contains("# ready pose: elbow up"), "{copy}");
        assert!(copy.contains("profile = \"profiles/mast.toml\""), "{copy}");
        assert!(too_many(MAX_FILES + 1) && !too_many(MAX_FILES));
    }

    #[test]
    fn a_copy_missing_a_mesh_or_naming_one_outside_it_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let rig = Rig::load(&user_rig(tmp.path()), &[]).unwrap();
        let mut snap = rig.snapshot().unwrap();
        snap.files.remove("meshes/tag.stl");
        let e = snap.load(Path::new("rig")).unwrap_err().to_string();
        assert!(
            e.contains("meshes/tag.stl") && e.contains("not a file of the rig copy"),
            "{e}"
        );
        let mut snap = rig.snapshot().unwrap();
        let base = String::from_utf8(snap.files["mobile_base.urdf"].clone()).unwrap();
        let base = base.replace("meshes/tag.stl", "../../tag.stl");
        snap.files
            .insert("mobile_base.urdf".into(), base.into_bytes());
        let e = snap.load(Path::new("rig")).unwrap_err().to_string();
        assert!(e.contains("not a file of the rig copy"), "{e}");
    }

    #[test]
    fn built_in_rigs_copy_from_the_binary_and_two_files_of_one_name_both_stay() {
        for name in crate::robot::builtin_rig_names() {
            let rig = crate::robot::builtin_rig(name).unwrap();
            let snap = rig.snapshot().unwrap();
            let copy = snap.load(Path::new("rig")).unwrap();
            assert!(!copy.builtin);
            assert_eq!(rig_fingerprint(&copy), rig_fingerprint(&rig), "{name}");
        }
        // the dual PiPER's two arms share one URDF from another directory: kept once
        let snap = crate::robot::builtin_rig("dual_piper")
            .unwrap()
            .snapshot()
            .unwrap();
        let urdfs: Vec<&String> = snap.files.keys().filter(|k| k.ends_with(".urdf")).collect();
        assert_eq!(urdfs, ["mobile_base.urdf", "piper.urdf"]);
        let mut files = BTreeMap::new();
        files.insert("meshes/a.stl".to_string(), vec![]);
        assert_eq!(unique(&files, "meshes", "a.stl"), "meshes/1_a.stl");
        files.insert("meshes/1_a.stl".to_string(), vec![]);
        assert_eq!(unique(&files, "meshes", "a.stl"), "meshes/2_a.stl");
        assert_eq!(unique(&files, "meshes", "b.stl"), "meshes/b.stl");
        assert_eq!(unique(&files, "", "rig.toml"), "1_rig.toml");
        let mut t = "<mesh filename=\"x.stl\"/><mesh filename='x.stl'/>".to_string();
        assert_eq!(replace_attribute(&mut t, "x.stl", "meshes/x.stl"), 2);
        assert_eq!(
            t,
            "<mesh filename=\"meshes/x.stl\"/><mesh filename='meshes/x.stl'/>"
        );
    }

    #[test]
    fn load_rig_takes_a_name_or_a_file_and_says_which_it_is_not() {
        assert!(crate::robot::load_rig("ur5e", &[]).unwrap().builtin);
        let e = crate::robot::load_rig("ur5", &[]).unwrap_err().to_string();
        assert!(
            e.contains("ur5") && e.contains("neither a built-in rig (ur5e"),
            "{e}"
        );
        let tmp = tempfile::tempdir().unwrap();
        let p = user_rig(tmp.path());
        let r = crate::robot::load_rig(p.to_str().unwrap(), &[]).unwrap();
        assert!(!r.builtin);
        assert_eq!(r.name, "ur5e");
    }
}
