//! The CORe50 loader on a tree built from the real frame inventory, with the real sample frames
//! as images: instance counts, categories and the test-session split.

use std::io::Read;

use curio_tests::shared_path;

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn core50_tree_from_the_real_inventory() {
    let Some(meta) = shared_path("data/core50-sample/meta") else {
        return;
    };
    let Some(sample) = shared_path("data/core50-sample/core50_128x128") else {
        return;
    };
    // One real frame to stand in for every frame.
    let frame = std::fs::read_dir(sample.join("s1/o12"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let bytes = std::fs::read(&frame).unwrap();
    let zip_bytes = std::fs::read(meta.join("frame_inventory_bbox.zip")).unwrap();
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(zip_bytes)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("core50_128x128");
    // Objects 1, 7, 23 and 50 (categories 0, 1, 4, 9) in every session.
    let objects = [1usize, 7, 23, 50];
    // Official per-(object, session) counts of the 128x128 release: the inventory lists 300
    // frames everywhere, the release lacks some, so only the first `count` are laid out.
    let counts_text = std::fs::read_to_string(meta.join("frame_counts_128x128.tsv")).unwrap();
    let mut official = std::collections::BTreeMap::new();
    for line in counts_text.lines().filter(|l| l.starts_with('o')) {
        let cols: Vec<&str> = line.split('\t').collect();
        let o: usize = cols[0][1..].parse().unwrap();
        for (s, n) in cols.iter().enumerate().skip(1).take(11) {
            official.insert((s, o), n.parse::<usize>().unwrap());
        }
    }
    let mut expected_frames = std::collections::BTreeMap::new();
    for s in 1..=11usize {
        for &o in &objects {
            let Ok(mut f) = zip.by_name(&format!("bbox/s{s}/CropC_o{o}.txt")) else {
                continue;
            };
            let mut text = String::new();
            f.read_to_string(&mut text).unwrap();
            let d = root.join(format!("s{s}/o{o}"));
            std::fs::create_dir_all(&d).unwrap();
            let mut n = 0;
            for line in text
                .lines()
                .filter(|l| l.starts_with("Color"))
                .take(official[&(s, o)])
            {
                // Inventory frame k is file C_SS_OO_(k+1).png in the 128x128 release.
                let num: usize = line[5..8].parse().unwrap();
                std::fs::write(
                    d.join(format!("C_{s:02}_{o:02}_{:03}.png", num + 1)),
                    &bytes,
                )
                .unwrap();
                n += 1;
            }
            assert_eq!(n, official[&(s, o)]);
            expected_frames.insert((s, o), n);
        }
    }
    let split = curio_data::core50::Core50Split::default();
    let idx = curio_data::core50::load(dir.path(), &split).unwrap();
    let train_sessions = expected_frames
        .keys()
        .filter(|(s, _)| ![3, 7, 10].contains(s))
        .count();
    assert_eq!(train_sessions, 8 * objects.len());
    assert_eq!(idx.train.len(), train_sessions);
    for inst in &idx.train {
        let (s, o): (usize, usize) = {
            let mut it = inst.name.split('/');
            (
                it.next().unwrap()[1..].parse().unwrap(),
                it.next().unwrap()[1..].parse().unwrap(),
            )
        };
        assert!(![3, 7, 10].contains(&s));
        assert_eq!(inst.label, (o - 1) / 5);
        assert_eq!(inst.items.len(), expected_frames[&(s, o)], "{}", inst.name);
    }
    let test_frames: usize = expected_frames
        .iter()
        .filter(|((s, _), _)| [3, 7, 10].contains(s))
        .map(|(_, n)| n)
        .sum();
    assert_eq!(idx.test.len(), test_frames);
    assert!(idx.test.iter().all(|&i| {
        let p = idx.items[i].source.describe();
        p.contains("/s3/") || p.contains("/s7/") || p.contains("/s10/")
    }));
    // Frame counts are not all 300: the inventory is read, not assumed.
    assert!(expected_frames.values().any(|&n| n != 300));
    let mut labels: Vec<usize> = idx.train.iter().map(|i| i.label).collect();
    labels.dedup();
    assert_eq!(
        labels
            .iter()
            .collect::<std::collections::BTreeSet<_>>()
            .len(),
        4
    );
    assert_eq!(idx.classes[9], "remote control");
    // A tree without sessions is a clear error.
    let e = curio_data::core50::load(&dir.path().join("core50_128x128/s1/o1"), &split)
        .unwrap_err()
        .to_string();
    assert!(e.contains("core50_128x128/sS/oO"), "{e}");
}
