//! The geo index as one flat file beside the store, mapped read-only by every process that mines
//! or serves windows, so that k miners and the feature cache share one copy of the train split's
//! positions, headings and kd-tree (~80 B a train image) through the page cache instead of each
//! building its own.
//!
//! # File layout (`<store>/geo-<split>.idx`, little-endian, every section 64-byte aligned)
//! `Header`, then positions `[f64; 2]`, unit headings `[f64; 2]`, yaws `f64`, image ids `u64`,
//! traversals `u32` and conditions `u8` (each present only when its flag is set), the sampling
//! grid's items `u32` (points sorted by cell), its cells (`Cell`, sorted), and the kd-tree
//! archived by rkyv (kiddo's `ArchivedR8ImmutableKdTree`, queried in place).
//!
//! The header holds a key (a hash of the store entries the index is built from) and a checksum
//! of everything after it: a file of another store state, or a truncated or damaged one, is
//! rebuilt, never trusted. The first process builds it under a lock (`.lock` beside it), writes a
//! temporary file, fsyncs and renames it into place; the others wait on the lock and map the
//! result. A store directory that cannot be written to leaves each process its own copy.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use kiddo::immutable::float::kdtree::{ArchivedR8ImmutableKdTree, ImmutableKdTree};
use rkyv::util::AlignedVec;

use quarry_store::{Split, Store};

/// The kd-tree type of the index (kiddo's default bucket size, u64 items).
pub(crate) type Tree = ImmutableKdTree<f64, u64, 2, 32>;
/// The tree as it lies in the file.
pub(crate) type ArchivedTree = ArchivedR8ImmutableKdTree<f64, u64, 2, 32>;

const MAGIC: [u8; 8] = *b"QGEOIDX\0";
/// Bumped whenever the layout or what goes into it changes (an old file is then rebuilt).
const VERSION: u32 = 1;
const ALIGN: usize = 64;
const HAS_TRAVERSAL: u32 = 1;
const HAS_CONDITION: u32 = 2;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Header {
    magic: [u8; 8],
    version: u32,
    flags: u32,
    n: u64,
    n_cells: u64,
    key: u64,
    checksum: u64,
    tree_len: u64,
    /// The grid's cell size in metres as bits: another cell size is another index.
    cell_bits: u64,
}
const HEADER_LEN: usize = std::mem::size_of::<Header>();

/// One occupied grid cell and its run of grid items.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct Cell {
    pub cx: i64,
    pub cy: i64,
    pub start: u32,
    pub end: u32,
}

/// What an index is built from.
pub(crate) struct Parts {
    pub ids: Vec<u64>,
    pub pos: Vec<[f64; 2]>,
    pub yaw: Vec<f64>,
    pub traversal: Option<Vec<u32>>,
    pub condition: Option<Vec<u8>>,
}

/// The bytes an index lies in: built in this process, or mapped from the shared file.
pub(crate) enum Bytes {
    Owned(AlignedVec<ALIGN>),
    Mapped(memmap2::Mmap),
}

impl Bytes {
    pub fn as_slice(&self) -> &[u8] {
        match self {
            Bytes::Owned(v) => v.as_slice(),
            Bytes::Mapped(map) => map,
        }
    }
}

/// Byte ranges of the sections.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Layout {
    pub pos: usize,
    pub heading: usize,
    pub yaw: usize,
    pub ids: usize,
    pub traversal: Option<usize>,
    pub condition: Option<usize>,
    pub items: usize,
    pub cells: usize,
    pub tree: usize,
    pub end: usize,
}

fn align(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

impl Layout {
    fn of(n: usize, n_cells: usize, flags: u32, tree_len: usize) -> Self {
        let mut at = align(HEADER_LEN);
        let mut take = |bytes: usize| {
            let here = at;
            at = align(at + bytes);
            here
        };
        let pos = take(16 * n);
        let heading = take(16 * n);
        let yaw = take(8 * n);
        let ids = take(8 * n);
        let traversal = (flags & HAS_TRAVERSAL != 0).then(|| take(4 * n));
        let condition = (flags & HAS_CONDITION != 0).then(|| take(n));
        let items = take(4 * n);
        let cells = take(std::mem::size_of::<Cell>() * n_cells);
        let tree = take(tree_len);
        Layout { pos, heading, yaw, ids, traversal, condition, items, cells, tree, end: tree + tree_len }
    }
}

/// FNV-1a over 8-byte words (the tail zero-padded): a change detector, not a defence against
/// someone forging a file.
fn fnv(h: u64, bytes: &[u8]) -> u64 {
    let mut h = h;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        h = (h ^ u64::from_le_bytes(c.try_into().expect("8 bytes"))).wrapping_mul(0x100_0000_01b3);
    }
    let rest = chunks.remainder();
    if !rest.is_empty() {
        let mut last = [0u8; 8];
        last[..rest.len()].copy_from_slice(rest);
        h = (h ^ u64::from_le_bytes(last)).wrapping_mul(0x100_0000_01b3);
    }
    h
}
const FNV_SEED: u64 = 0xcbf2_9ce4_8422_2325;

/// The key of `split`'s index in `store`: a hash of every field the index holds, of each entry
/// of the split in id order, and their count. Reads the mapped store index; allocates nothing.
pub(crate) fn key_of(store: &Store, split: Split) -> (u64, usize) {
    let mut h = fnv(FNV_SEED, &(split as u8 as u64).to_le_bytes());
    let mut n = 0;
    for e in store.entries().iter().filter(|e| e.split == split as u8) {
        let words = [
            e.image_id,
            e.easting.to_bits(),
            e.northing.to_bits(),
            e.yaw.to_bits(),
            u64::from(e.sequence) | (u64::from(e.condition) << 32),
        ];
        h = fnv(h, bytemuck::cast_slice(&words));
        n += 1;
    }
    (fnv(h, &(n as u64).to_le_bytes()), n)
}

/// The parts of `split`'s index in `store` (its entries in id order).
pub(crate) fn parts_of(store: &Store, split: Split) -> Parts {
    let sel = || store.entries().iter().filter(move |e| e.split == split as u8);
    Parts {
        ids: sel().map(|e| e.image_id).collect(),
        pos: sel().map(|e| [e.easting, e.northing]).collect(),
        yaw: sel().map(|e| e.yaw).collect(),
        traversal: Some(sel().map(|e| e.sequence).collect()),
        condition: Some(sel().map(|e| e.condition).collect()),
    }
}

/// The grid's cell of a point (saturating casts: far-off or non-finite points land in edge cells).
pub(crate) fn cell_of(p: &[f64; 2], size: f64) -> (i64, i64) {
    ((p[0] / size).floor() as i64, (p[1] / size).floor() as i64)
}

/// Serializes `parts` into the file's layout under `key`.
pub(crate) fn encode(parts: &Parts, key: u64, cell_size: f64) -> AlignedVec<ALIGN> {
    let n = parts.pos.len();
    let heading: Vec<[f64; 2]> = parts.yaw.iter().map(|y| [y.cos(), y.sin()]).collect();
    let mut items: Vec<u32> = (0..n as u32).collect();
    items.sort_by_key(|&i| cell_of(&parts.pos[i as usize], cell_size));
    let mut cells = Vec::new();
    let mut a = 0;
    while a < n {
        let c = cell_of(&parts.pos[items[a] as usize], cell_size);
        let b = a + items[a..].iter().take_while(|&&i| cell_of(&parts.pos[i as usize], cell_size) == c).count();
        cells.push(Cell { cx: c.0, cy: c.1, start: a as u32, end: b as u32 });
        a = b;
    }
    let tree: Tree = ImmutableKdTree::new_from_slice(&parts.pos);
    let tree_bytes =
        rkyv::to_bytes::<rkyv::rancor::Error>(&tree).expect("serializing a kd-tree into memory cannot fail");
    drop(tree);
    let flags =
        parts.traversal.as_ref().map_or(0, |_| HAS_TRAVERSAL) | parts.condition.as_ref().map_or(0, |_| HAS_CONDITION);
    let l = Layout::of(n, cells.len(), flags, tree_bytes.len());
    let mut out = AlignedVec::<ALIGN>::with_capacity(l.end);
    out.resize(l.end, 0);
    let mut put = |at: usize, bytes: &[u8]| out[at..at + bytes.len()].copy_from_slice(bytes);
    put(l.pos, bytemuck::cast_slice(&parts.pos));
    put(l.heading, bytemuck::cast_slice(&heading));
    put(l.yaw, bytemuck::cast_slice(&parts.yaw));
    put(l.ids, bytemuck::cast_slice(&parts.ids));
    if let (Some(at), Some(t)) = (l.traversal, &parts.traversal) {
        put(at, bytemuck::cast_slice(t));
    }
    if let (Some(at), Some(c)) = (l.condition, &parts.condition) {
        put(at, c);
    }
    put(l.items, bytemuck::cast_slice(&items));
    put(l.cells, bytemuck::cast_slice(&cells));
    put(l.tree, &tree_bytes);
    let header = Header {
        magic: MAGIC,
        version: VERSION,
        flags,
        n: n as u64,
        n_cells: cells.len() as u64,
        key,
        checksum: 0,
        tree_len: tree_bytes.len() as u64,
        cell_bits: cell_size.to_bits(),
    };
    out[..HEADER_LEN].copy_from_slice(bytemuck::bytes_of(&header));
    let checksum = fnv(FNV_SEED, &out[HEADER_LEN..]);
    out[..HEADER_LEN].copy_from_slice(bytemuck::bytes_of(&Header { checksum, ..header }));
    out
}

/// The sections of an index's bytes, checked: the magic, version, cell size, key (when given),
/// lengths and, with `verify`, the checksum; returns the layout, the points and the cells. The
/// error says what does not match.
pub(crate) fn check(
    bytes: &[u8],
    key: Option<u64>,
    cell_size: f64,
    verify: bool,
) -> Result<(Layout, usize, usize), String> {
    if bytes.len() < HEADER_LEN {
        return Err(format!("{} bytes, shorter than its header", bytes.len()));
    }
    let h: Header = bytemuck::pod_read_unaligned(&bytes[..HEADER_LEN]);
    if h.magic != MAGIC {
        return Err("not a quarry geo index".into());
    }
    if h.version != VERSION || h.cell_bits != cell_size.to_bits() {
        return Err(format!("written by another version of quarry (format {})", h.version));
    }
    if key.is_some_and(|k| k != h.key) {
        return Err("built from another state of the store".into());
    }
    let (Ok(n), Ok(n_cells), Ok(tree_len)) =
        (usize::try_from(h.n), usize::try_from(h.n_cells), usize::try_from(h.tree_len))
    else {
        return Err("sizes out of range".into());
    };
    if n > u32::MAX as usize || n_cells > n || tree_len > bytes.len() {
        return Err("sizes out of range".into());
    }
    let l = Layout::of(n, n_cells, h.flags, tree_len);
    if l.end != bytes.len() {
        return Err(format!("{} bytes where its header needs {} (truncated?)", bytes.len(), l.end));
    }
    if verify && fnv(FNV_SEED, &bytes[HEADER_LEN..]) != h.checksum {
        return Err("its checksum does not match (damaged)".into());
    }
    Ok((l, n, n_cells))
}

/// How an index came to be: what [`crate::GeoIndex::sharing`] reports.
#[derive(Clone, Debug, PartialEq)]
pub enum Sharing {
    /// Built in this process and kept to itself (built from points, not a store).
    Private,
    /// Mapped from the shared file beside the store.
    Mapped(PathBuf),
    /// Built in this process because the shared file could not be written or mapped (the
    /// reason): a private copy.
    Fallback(String),
}

impl std::fmt::Display for Sharing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Sharing::Private => write!(f, "private (built from points)"),
            Sharing::Mapped(p) => write!(f, "shared, mapped from {}", p.display()),
            Sharing::Fallback(why) => write!(f, "a private copy: {why}"),
        }
    }
}

/// The index bytes of `split` of `store`: mapped from its shared file, built and written there
/// first when missing or stale, built privately when that fails.
pub(crate) fn shared_bytes(store: &Store, split: Split, key: u64, cell_size: f64) -> (Bytes, Sharing) {
    let path = store.dir().join(format!("geo-{}.idx", split.name()));
    match open_or_build(&path, key, cell_size, || parts_of(store, split)) {
        Ok(b) => (b, Sharing::Mapped(path)),
        Err(why) => {
            let why = format!("{}: {why}; this process keeps its own copy of the geo index", path.display());
            tracing::warn!("{why}");
            (Bytes::Owned(encode(&parts_of(store, split), key, cell_size)), Sharing::Fallback(why))
        }
    }
}

/// Maps `path` when it holds the index of `key`.
fn map_valid(path: &Path, key: u64, cell_size: f64) -> Result<Option<Bytes>, String> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("opening it: {e}")),
    };
    // SAFETY: the file is only ever replaced by rename, never written in place, so the mapped
    // inode does not change under the map.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| format!("mapping it: {e}"))?;
    match check(&map, Some(key), cell_size, true) {
        Ok(_) => Ok(Some(Bytes::Mapped(map))),
        Err(why) => {
            tracing::info!(path = %path.display(), "the shared geo index is rebuilt: {why}");
            Ok(None)
        }
    }
}

fn open_or_build(path: &Path, key: u64, cell_size: f64, parts: impl FnOnce() -> Parts) -> Result<Bytes, String> {
    if let Some(b) = map_valid(path, key, cell_size)? {
        return Ok(b);
    }
    let lock_path = path.with_extension("idx.lock");
    let lock = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .map_err(|e| format!("creating {}: {e}", lock_path.display()))?;
    // Another process building the same index: wait for it, then map what it wrote.
    lock.lock().map_err(|e| format!("locking {}: {e}", lock_path.display()))?;
    if let Some(b) = map_valid(path, key, cell_size)? {
        return Ok(b);
    }
    let t = std::time::Instant::now();
    let bytes = encode(&parts(), key, cell_size);
    let tmp = path.with_extension(format!("idx.tmp.{}", std::process::id()));
    let written = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        if let Some(dir) = path.parent() {
            File::open(dir)?.sync_all()?;
        }
        std::io::Result::Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(format!("writing it: {e}"));
    }
    tracing::info!(
        path = %path.display(),
        mib = bytes.len() as f64 / (1 << 20) as f64,
        seconds = t.elapsed().as_secs_f64(),
        "built the shared geo index"
    );
    drop(bytes);
    #[cfg(test)]
    tests::BUILT.lock().unwrap().push(path.to_path_buf());
    // Map the file now in place (not the bytes just built), so that this process shares the
    // pages of the one inode every other process maps.
    map_valid(path, key, cell_size)?.ok_or_else(|| "it does not read back as written".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GeoConfig, GeoIndex};
    use quarry_store::BuildOptions;
    use quarry_world::{World, WorldConfig};

    /// Every shared file this process built (the tests count the builds of their own store).
    pub(super) static BUILT: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

    fn builds(path: &Path) -> usize {
        BUILT.lock().unwrap().iter().filter(|p| *p == path).count()
    }

    fn store(dir: &Path) -> Store {
        World::generate(WorldConfig::new(3, 4000))
            .write_store(
                dir,
                BuildOptions { encode: Default::default(), metadata_only: true, source: "t".into() },
                false,
                &|_, _| {},
            )
            .unwrap();
        // SAFETY: private test store.
        unsafe { Store::open(dir) }.unwrap()
    }

    /// Every positive list and radius query of `g`, in the order the index returns them.
    fn answers(g: &GeoIndex) -> Vec<Vec<u32>> {
        let cfg = GeoConfig { other_traversal: true, ..GeoConfig::default() };
        (0..g.len() as u32).step_by(7).flat_map(|a| [g.positives(a, &cfg), g.within(g.pos(a), 3.0)]).collect()
    }

    #[test]
    fn processes_share_one_file_that_answers_as_a_private_index_does_and_a_damaged_one_is_rebuilt() {
        let dir = tempfile::tempdir().unwrap();
        let st = store(&dir.path().join("s"));
        let path = st.dir().join("geo-train.idx");
        let p = parts_of(&st, Split::Train);
        let conditions = p.condition.clone().unwrap();
        // The archived tree answers in the order the tree built in memory does (mining picks
        // among positives in that order, so runs before and after sharing mine the same).
        let owned: Tree = ImmutableKdTree::new_from_slice(&p.pos);
        let in_memory: Vec<Vec<u64>> = (0..p.pos.len())
            .step_by(7)
            .map(|a| {
                owned.within_unsorted::<kiddo::SquaredEuclidean>(&p.pos[a], 100.0).iter().map(|n| n.item).collect()
            })
            .collect();
        let p_len = p.pos.len();
        let private = GeoIndex::new(p.ids, p.pos, p.yaw).unwrap().with_traversals(p.traversal.unwrap());
        assert_eq!(private.sharing(), &Sharing::Private);

        // Built by the first, mapped by the next (same inode), in the same order as built here.
        let first = GeoIndex::from_store(&st, Split::Train).unwrap();
        assert_eq!(first.sharing(), &Sharing::Mapped(path.clone()));
        let inode = || std::os::unix::fs::MetadataExt::ino(&std::fs::metadata(&path).unwrap());
        let ino = inode();
        let second = GeoIndex::from_store(&st, Split::Train).unwrap();
        assert_eq!(inode(), ino, "the second process maps the file, it does not rebuild it");
        assert_eq!(builds(&path), 1);
        assert_eq!(answers(&first), answers(&private));
        let archived: Vec<Vec<u64>> = (0..p_len)
            .step_by(7)
            .map(|a| {
                first
                    .tree
                    .within_unsorted::<kiddo::SquaredEuclidean>(&first.pos(a as u32), 100.0)
                    .iter()
                    .map(|n| n.item)
                    .collect()
            })
            .collect();
        assert_eq!(archived, in_memory);
        assert!(in_memory.iter().any(|v| v.len() > 20), "the queries find many points");
        assert_eq!(answers(&second), answers(&private));
        assert_eq!((0..first.len() as u32).map(|i| first.condition(i)).collect::<Vec<_>>(), conditions);

        // Damaged in place (a flipped byte deep in the tree), then truncated: each time the
        // next process rebuilds it and answers the same.
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 100;
        bytes[at] ^= 0x55;
        std::fs::write(&path, &bytes).unwrap();
        let third = GeoIndex::from_store(&st, Split::Train).unwrap();
        assert_eq!(third.sharing(), &Sharing::Mapped(path.clone()));
        assert_eq!(answers(&third), answers(&private));
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert_eq!(answers(&GeoIndex::from_store(&st, Split::Train).unwrap()), answers(&private));
        assert!(check(&std::fs::read(&path).unwrap(), None, crate::GRID_CELL, true).is_ok());

        // Another state of the store (its key differs): not reused.
        assert!(check(&std::fs::read(&path).unwrap(), Some(1), crate::GRID_CELL, true)
            .unwrap_err()
            .contains("another state"));
        // The other split gets its own file.
        let test = GeoIndex::from_store(&st, Split::Test).unwrap();
        assert_eq!(test.sharing(), &Sharing::Mapped(st.dir().join("geo-test.idx")));
        assert_ne!(test.len(), first.len());
    }

    #[test]
    fn a_store_directory_that_cannot_hold_the_file_leaves_a_private_copy_and_says_why() {
        let dir = tempfile::tempdir().unwrap();
        let st = store(&dir.path().join("s"));
        // A directory where the lock file would go: the file cannot be created (root ignores
        // permission bits, so a read-only directory would not do).
        std::fs::create_dir(st.dir().join("geo-train.idx.lock")).unwrap();
        let g = GeoIndex::from_store(&st, Split::Train).unwrap();
        let Sharing::Fallback(why) = g.sharing() else { panic!("{:?}", g.sharing()) };
        assert!(why.contains("geo-train.idx") && why.contains("own copy"), "{why}");
        let p = parts_of(&st, Split::Train);
        let private = GeoIndex::new(p.ids, p.pos, p.yaw).unwrap().with_traversals(p.traversal.unwrap());
        assert_eq!(answers(&g), answers(&private));
    }

    #[test]
    fn processes_starting_together_build_it_once() {
        let dir = tempfile::tempdir().unwrap();
        let st = store(&dir.path().join("s"));
        let gs: Vec<GeoIndex> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4).map(|_| s.spawn(|| GeoIndex::from_store(&st, Split::Train).unwrap())).collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(gs.iter().all(|g| matches!(g.sharing(), Sharing::Mapped(_))));
        assert_eq!(builds(&st.dir().join("geo-train.idx")), 1, "the others waited on the lock and mapped it");
        let left: Vec<_> = std::fs::read_dir(st.dir()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert!(!left.iter().any(|f| f.to_string_lossy().contains(".tmp")), "no temporary file left: {left:?}");
        assert!(gs.windows(2).all(|w| answers(&w[0]) == answers(&w[1])));
    }
}
