//! The place index of loop closure: a vocabulary tree of SIFT descriptors
//! (Nistér & Stewénius, CVPR 2006) with TF-IDF bags of words and an
//! inverted file, scored as DBoW2 does (Gálvez-López & Tardós, T-RO 2012).
//!
//! - **Vocabulary.** Hierarchical k-means: `branching` clusters per node by
//!   k-means++ and Lloyd iterations, `depth` levels, so up to
//!   `branching^depth` words. It is trained on the session's own keyframes
//!   (an evenly spread sample of their descriptors): the words then separate
//!   exactly the places this session saw, and no vocabulary file has to ship.
//!   Seeded, so the same session always gives the same words.
//! - **Bags of words.** A keyframe's vector holds, per word, its term
//!   frequency times `idf = ln(N / N_w)` (N keyframes, N_w of them with the
//!   word), normalised to unit L1 norm.
//! - **Score.** `s(a, b) = 1 − ½‖a − b‖₁ ∈ [0, 1]`, from the words the two
//!   share (the inverted file lists, per word, the keyframes that have it), so
//!   a query costs the length of the lists of its words, not the number of
//!   keyframes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::registration::sift::descriptor::LEN;

/// One node of the tree: a cluster centre and its children (none: a word).
#[derive(Debug, Clone)]
struct Node {
    /// First child in `nodes`, and how many (0: a leaf).
    first_child: u32,
    children: u32,
    /// The word of a leaf.
    word: u32,
}

/// A vocabulary tree.
#[derive(Debug, Clone)]
pub struct Vocabulary {
    nodes: Vec<Node>,
    /// Centre of node k at `centers[k * LEN..]`; the root's is unused.
    centers: Vec<f32>,
    words: usize,
}

fn to_f32(d: &[u8; LEN]) -> [f32; LEN] {
    d.map(f32::from)
}

/// Squared distance of two descriptors, in 16 independent lanes so that the
/// compiler can keep them in vector registers (a single running sum is a
/// serial dependency it may not reorder).
#[inline]
fn distance2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    for (ca, cb) in a.chunks_exact(16).zip(b.chunks_exact(16)) {
        for k in 0..16 {
            let d = ca[k] - cb[k];
            acc[k] += d * d;
        }
    }
    acc.iter().sum()
}

/// The position of the smallest of `distances` (the first of equals; 0 when empty).
#[inline]
fn closest(distances: impl Iterator<Item = f32>) -> usize {
    let mut best = (0, f32::INFINITY);
    for (k, d) in distances.enumerate() {
        if d < best.1 {
            best = (k, d);
        }
    }
    best.0
}

impl Vocabulary {
    /// Trains a tree of `branching` children per node and `depth` levels on
    /// the descriptors of `images` (one slice per image, taken as one
    /// sequence; at most `max_training` of them, evenly spread), with
    /// `iterations` Lloyd iterations per node. Only the sample is copied:
    /// the post-session stage's keyframes hold hundreds of megabytes of
    /// descriptors, of which training takes 20 000.
    pub fn train(
        images: &[&[[u8; LEN]]],
        branching: usize,
        depth: usize,
        iterations: usize,
        max_training: usize,
        seed: u64,
    ) -> Self {
        let total: usize = images.iter().map(|d| d.len()).sum();
        let step = total.div_ceil(max_training.max(1)).max(1);
        let data: Vec<[f32; LEN]> = images
            .iter()
            .flat_map(|d| d.iter())
            .step_by(step)
            .map(to_f32)
            .collect();
        let mut vocabulary = Self {
            nodes: vec![Node {
                first_child: 0,
                children: 0,
                word: 0,
            }],
            centers: vec![0.0; LEN],
            words: 0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let all: Vec<u32> = (0..data.len() as u32).collect();
        // Breadth first, so that node numbering does not depend on recursion.
        let mut queue = std::collections::VecDeque::from([(0usize, all, 0usize)]);
        while let Some((node, members, level)) = queue.pop_front() {
            if level >= depth || members.len() <= branching {
                vocabulary.nodes[node].word = vocabulary.words as u32;
                vocabulary.words += 1;
                continue;
            }
            let (centers, assignment) = kmeans(&data, &members, branching, iterations, &mut rng);
            let first = vocabulary.nodes.len();
            let k = centers.len();
            vocabulary.nodes[node].first_child = first as u32;
            vocabulary.nodes[node].children = k as u32;
            for c in &centers {
                vocabulary.nodes.push(Node {
                    first_child: 0,
                    children: 0,
                    word: 0,
                });
                vocabulary.centers.extend_from_slice(c);
            }
            let mut groups: Vec<Vec<u32>> = vec![Vec::new(); k];
            for (m, a) in members.iter().zip(assignment) {
                groups[a].push(*m);
            }
            for (c, group) in groups.into_iter().enumerate() {
                queue.push_back((first + c, group, level + 1));
            }
        }
        vocabulary
    }

    /// Number of words (leaves).
    pub fn words(&self) -> usize {
        self.words
    }

    fn center(&self, node: usize) -> &[f32] {
        &self.centers[node * LEN..(node + 1) * LEN]
    }

    /// The word of a descriptor: down the tree, nearest centre at each level.
    pub fn word(&self, descriptor: &[u8; LEN]) -> u32 {
        let d = to_f32(descriptor);
        let mut node = 0;
        loop {
            let n = &self.nodes[node];
            if n.children == 0 {
                return n.word;
            }
            let first = n.first_child as usize;
            node = first
                + closest((0..n.children as usize).map(|c| distance2(&d, self.center(first + c))));
        }
    }

    /// Word counts of a set of descriptors, sorted by word.
    pub fn histogram(&self, descriptors: &[[u8; LEN]]) -> Vec<(u32, u32)> {
        let mut words: Vec<u32> = descriptors.iter().map(|d| self.word(d)).collect();
        words.sort_unstable();
        let mut out: Vec<(u32, u32)> = Vec::new();
        for w in words {
            match out.last_mut() {
                Some((last, n)) if *last == w => *n += 1,
                _ => out.push((w, 1)),
            }
        }
        out
    }
}

/// k-means++ seeds and Lloyd iterations over `members` of `data`: the
/// centres and each member's cluster. Fewer than `k` centres when the
/// members have fewer distinct points.
fn kmeans(
    data: &[[f32; LEN]],
    members: &[u32],
    k: usize,
    iterations: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<[f32; LEN]>, Vec<usize>) {
    let point = |m: u32| &data[m as usize];
    let mut centers: Vec<[f32; LEN]> = vec![*point(members[rng.random_range(0..members.len())])];
    let mut nearest: Vec<f32> = members
        .iter()
        .map(|&m| distance2(point(m), &centers[0]))
        .collect();
    while centers.len() < k {
        let total: f64 = nearest.iter().map(|&d| f64::from(d)).sum();
        if total <= 0.0 {
            break;
        }
        let mut pick = rng.random_range(0.0..total);
        let mut chosen = members.len() - 1;
        for (i, &d) in nearest.iter().enumerate() {
            pick -= f64::from(d);
            if pick <= 0.0 {
                chosen = i;
                break;
            }
        }
        let c = *point(members[chosen]);
        for (n, &m) in nearest.iter_mut().zip(members) {
            *n = n.min(distance2(point(m), &c));
        }
        centers.push(c);
    }
    let mut assignment = vec![0usize; members.len()];
    for _ in 0..iterations.max(1) {
        let mut changed = false;
        for (a, &m) in assignment.iter_mut().zip(members) {
            let p = point(m);
            let best = closest(centers.iter().map(|c| distance2(p, c)));
            changed |= best != *a;
            *a = best;
        }
        let mut sums = vec![[0f64; LEN]; centers.len()];
        let mut counts = vec![0usize; centers.len()];
        for (&a, &m) in assignment.iter().zip(members) {
            counts[a] += 1;
            for (s, v) in sums[a].iter_mut().zip(point(m)) {
                *s += f64::from(*v);
            }
        }
        for ((c, s), n) in centers.iter_mut().zip(&sums).zip(&counts) {
            if *n > 0 {
                for (cv, sv) in c.iter_mut().zip(s) {
                    *cv = (*sv / *n as f64) as f32;
                }
            }
        }
        if !changed {
            break;
        }
    }
    (centers, assignment)
}

/// A TF-IDF bag of words, L1-normalised, sorted by word.
pub type BowVector = Vec<(u32, f32)>;

/// The keyframes' bags of words and the inverted file over them.
pub struct Database {
    vectors: Vec<BowVector>,
    /// Per word: (document, weight) of every document that has it.
    inverted: Vec<Vec<(u32, f32)>>,
    /// Per word, its inverse document frequency over the documents.
    idf: Vec<f64>,
}

impl Database {
    /// Documents from word histograms (one per keyframe), with idf from the
    /// documents themselves.
    pub fn new(histograms: &[Vec<(u32, u32)>], words: usize) -> Self {
        let n = histograms.len().max(1) as f64;
        let mut containing = vec![0u32; words];
        for h in histograms {
            for &(w, _) in h {
                containing[w as usize] += 1;
            }
        }
        let idf: Vec<f64> = containing
            .iter()
            .map(|&c| if c > 0 { (n / f64::from(c)).ln() } else { 0.0 })
            .collect();
        let mut db = Self {
            vectors: Vec::with_capacity(histograms.len()),
            inverted: vec![Vec::new(); words],
            idf,
        };
        for (doc, h) in histograms.iter().enumerate() {
            let v = db.vector(h);
            for &(w, x) in &v {
                db.inverted[w as usize].push((doc as u32, x));
            }
            db.vectors.push(v);
        }
        db
    }

    /// The TF-IDF vector of a word histogram, by this database's idf.
    fn vector(&self, histogram: &[(u32, u32)]) -> BowVector {
        let total: u32 = histogram.iter().map(|(_, c)| c).sum();
        let mut v: BowVector = histogram
            .iter()
            .map(|&(w, c)| {
                let tf = f64::from(c) / f64::from(total.max(1));
                (w, (tf * self.idf[w as usize]) as f32)
            })
            .filter(|(_, x)| *x > 0.0)
            .collect();
        let norm: f32 = v.iter().map(|(_, x)| x).sum();
        if norm > 0.0 {
            v.iter_mut().for_each(|(_, x)| *x /= norm);
        }
        v
    }

    pub fn len(&self) -> usize {
        self.vectors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vectors.is_empty()
    }

    /// `1 − ½‖a − b‖₁` of documents a and b.
    pub fn score(&self, a: usize, b: usize) -> f32 {
        let (va, vb) = (&self.vectors[a], &self.vectors[b]);
        let (mut i, mut j, mut shared) = (0, 0, 0.0f32);
        while i < va.len() && j < vb.len() {
            match va[i].0.cmp(&vb[j].0) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    let (x, y) = (va[i].1, vb[j].1);
                    shared += x + y - (x - y).abs();
                    i += 1;
                    j += 1;
                }
            }
        }
        0.5 * shared
    }

    /// Scores of document `query` against every document `allowed` admits
    /// that shares a word with it, best first.
    pub fn query(&self, query: usize, allowed: impl Fn(usize) -> bool) -> Vec<(usize, f32)> {
        self.scores(&self.vectors[query], |d| d != query && allowed(d))
    }

    /// Scores of an image outside the database, by its word histogram,
    /// against every document `allowed` admits, best first (live
    /// relocalisation's query).
    pub fn query_histogram(
        &self,
        histogram: &[(u32, u32)],
        allowed: impl Fn(usize) -> bool,
    ) -> Vec<(usize, f32)> {
        self.scores(&self.vector(histogram), allowed)
    }

    fn scores(&self, vector: &BowVector, allowed: impl Fn(usize) -> bool) -> Vec<(usize, f32)> {
        let mut scores: rustc_hash::FxHashMap<u32, f32> = rustc_hash::FxHashMap::default();
        for &(w, x) in vector {
            for &(doc, y) in &self.inverted[w as usize] {
                if allowed(doc as usize) {
                    *scores.entry(doc).or_default() += x + y - (x - y).abs();
                }
            }
        }
        let mut out: Vec<(usize, f32)> = scores
            .into_iter()
            .map(|(d, s)| (d as usize, 0.5 * s))
            .collect();
        out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Random descriptors of `places` places, each place a set of 80
    /// prototypes; a view of a place shows its prototypes with noise.
    fn views(places: usize, seed: u64) -> (Vec<Vec<[u8; LEN]>>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let prototypes: Vec<Vec<[u8; LEN]>> = (0..places)
            .map(|_| {
                (0..80)
                    .map(|_| std::array::from_fn(|_| rng.random_range(0..120u8)))
                    .collect()
            })
            .collect();
        let mut out = Vec::new();
        let mut place_of = Vec::new();
        for _round in 0..2 {
            for (p, protos) in prototypes.iter().enumerate() {
                let mut view: Vec<[u8; LEN]> = Vec::new();
                for d in protos {
                    if rng.random_bool(0.7) {
                        view.push(d.map(|v| v.saturating_add(rng.random_range(0..6u8))));
                    }
                }
                out.push(view);
                place_of.push(p);
            }
        }
        (out, place_of)
    }

    #[test]
    fn a_revisited_place_scores_best_among_all_others() {
        let places = 30;
        let (views, place_of) = views(places, 5);
        let images: Vec<&[[u8; LEN]]> = views.iter().map(Vec::as_slice).collect();
        let vocabulary = Vocabulary::train(&images, 8, 3, 8, 20_000, 1);
        assert!(vocabulary.words() > 100, "{} words", vocabulary.words());
        let histograms: Vec<_> = views.iter().map(|v| vocabulary.histogram(v)).collect();
        let db = Database::new(&histograms, vocabulary.words());
        // Each view of the second round finds its first-round view first.
        for q in places..2 * places {
            let best = db.query(q, |d| d < places);
            assert_eq!(
                place_of[best[0].0],
                place_of[q],
                "query {q}: {:?}",
                &best[..3]
            );
            assert!((db.score(q, best[0].0) - best[0].1).abs() < 1e-5);
        }
        // An image outside the database finds the same place by its histogram.
        let outside = db.query_histogram(&histograms[places + 4], |d| d < places);
        assert_eq!(place_of[outside[0].0], place_of[places + 4]);
        assert!((outside[0].1 - db.score(places + 4, outside[0].0)).abs() < 1e-5);
        // A document scores 1 with itself, and training is deterministic.
        assert!((db.score(3, 3) - 1.0).abs() < 1e-5);
        let again = Vocabulary::train(&images, 8, 3, 8, 20_000, 1);
        assert_eq!(again.histogram(&views[0]), vocabulary.histogram(&views[0]));
        // Trained on every other descriptor (a sample), from one slice or
        // from many: the same tree.
        let all: Vec<[u8; LEN]> = views.iter().flatten().copied().collect();
        let sampled = Vocabulary::train(&images, 8, 3, 8, all.len() / 2, 1);
        let whole = Vocabulary::train(&[&all], 8, 3, 8, all.len() / 2, 1);
        assert_eq!(sampled.histogram(&views[7]), whole.histogram(&views[7]));
    }
}
