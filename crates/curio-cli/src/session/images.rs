//! The open question's images as the person is shown them: by question id and position only,
//! from under the data set's root.

use std::path::Path;

use super::Question;

/// The open question's images, readable while the learner draws ahead
/// ([`Session::draw_ahead_while`]).
pub struct QuestionImages<'s> {
    pub(super) open: Option<&'s Question>,
    pub(super) idx: &'s curio_data::IdxCache,
}

impl QuestionImages<'_> {
    /// Image `k` of question `id` while it is the open one, as the person is shown it: encoded
    /// bytes and a file extension, never a name (paths carry the class). Only files under
    /// `root` are read (symlinks resolved); an IDX image (`file#index`) is decoded and given as
    /// PNG.
    pub fn open_image(&self, id: u64, k: usize, root: &Path) -> Option<(Vec<u8>, &'static str)> {
        // A root that is not absolute (say empty, when it could not be resolved) would let
        // `starts_with` accept every path.
        if !root.is_absolute() {
            return None;
        }
        let src = self.open.filter(|q| q.id == id)?.images.get(k)?;
        let under = |p: &Path| {
            let real = std::fs::canonicalize(p).ok()?;
            (real.starts_with(root) && real.is_file()).then_some(real)
        };
        if let Some(real) = under(Path::new(src)) {
            let ext = match real.extension().and_then(|e| e.to_str()) {
                Some(e) if e.eq_ignore_ascii_case("png") => "png",
                _ => "jpg",
            };
            return Some((std::fs::read(&real).ok()?, ext));
        }
        let (file, index) = src.rsplit_once('#')?;
        let real = under(Path::new(file))?;
        let img = self.idx.image(&real, index.parse().ok()?).ok()?;
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png).ok()?;
        Some((png.into_inner(), "png"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::{tests, Session};
    use curio_registry::Registry;

    #[test]
    fn only_images_under_the_root_are_shown() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("root");
        std::fs::create_dir_all(&root).unwrap();
        image::RgbImage::from_pixel(3, 3, image::Rgb([1, 2, 3]))
            .save(root.join("in.png"))
            .unwrap();
        let outside = dir.path().join("outside.png");
        std::fs::copy(root.join("in.png"), &outside).unwrap();
        std::os::unix::fs::symlink(&outside, root.join("link.png")).unwrap();
        let mut prep = tests::prepared();
        let srcs: Vec<String> = ["in.png", "link.png", "../outside.png", "in.png#0"]
            .iter()
            .map(|f| root.join(f).display().to_string())
            .collect();
        prep.sources = vec![srcs; prep.instances.len()];
        let mut cfg = curio_eval::EvalConfig::parse(tests::CONFIG, "t.toml".as_ref()).unwrap();
        let registry = Registry::with_builtins();
        let mut s =
            Session::open(&mut cfg, &prep, &dir.path().join("s.json"), 1, &registry).unwrap();
        assert!(s.open_image(1, 0, &root).is_none(), "no open question yet");
        let id = s.question().unwrap().unwrap().id;
        let root = std::fs::canonicalize(&root).unwrap();
        let (bytes, ext) = s.open_image(id, 0, &root).unwrap();
        assert_eq!(
            (bytes, ext),
            (std::fs::read(root.join("in.png")).unwrap(), "png")
        );
        for k in 1..5 {
            assert!(s.open_image(id, k, &root).is_none(), "image {k}");
        }
        assert!(
            s.open_image(id, 0, Path::new("")).is_none(),
            "an empty root is no root"
        );
    }
}
