//! Graph bookkeeping shared by the solvers: adjacency lists, a greedy colouring (independent sets
//! for parallel ICM) and wavefront levels (for parallel sequential message passing).

/// One incidence of an edge at a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Incident {
    /// Edge index in the problem.
    pub edge: u32,
    /// The node at the other end.
    pub other: u32,
    /// True when this node is the edge's first node `edges[edge][0]`.
    pub first: bool,
}

/// Compressed adjacency lists (each edge appears at both ends, in edge order).
#[derive(Debug, Clone)]
pub(crate) struct Adjacency {
    start: Vec<usize>,
    list: Vec<Incident>,
}

impl Adjacency {
    pub fn new(n_nodes: usize, edges: &[[u32; 2]]) -> Self {
        let mut deg = vec![0usize; n_nodes + 1];
        for &[p, q] in edges {
            deg[p as usize + 1] += 1;
            deg[q as usize + 1] += 1;
        }
        for i in 0..n_nodes {
            deg[i + 1] += deg[i];
        }
        let start = deg;
        let mut fill = start.clone();
        let mut list = vec![Incident { edge: 0, other: 0, first: false }; 2 * edges.len()];
        for (e, &[p, q]) in edges.iter().enumerate() {
            list[fill[p as usize]] = Incident { edge: e as u32, other: q, first: true };
            fill[p as usize] += 1;
            list[fill[q as usize]] = Incident { edge: e as u32, other: p, first: false };
            fill[q as usize] += 1;
        }
        Self { start, list }
    }

    /// The incidences of node `p`.
    pub fn of(&self, p: usize) -> &[Incident] {
        &self.list[self.start[p]..self.start[p + 1]]
    }

    pub fn n_nodes(&self) -> usize {
        self.start.len() - 1
    }
}

/// Greedy colouring in node order: colour classes are independent sets (no edge inside a class).
/// A lexicographic grid gets the two checkerboard colours.
pub(crate) fn colour_classes(adj: &Adjacency) -> Vec<Vec<u32>> {
    let n = adj.n_nodes();
    let mut colour = vec![u32::MAX; n];
    let mut classes: Vec<Vec<u32>> = Vec::new();
    let mut used: Vec<bool> = Vec::new();
    for p in 0..n {
        used.clear();
        used.resize(classes.len() + 1, false);
        for inc in adj.of(p) {
            let c = colour[inc.other as usize];
            if c != u32::MAX {
                used[c as usize] = true;
            }
        }
        let c = used.iter().position(|&u| !u).unwrap_or(classes.len());
        if c == classes.len() {
            classes.push(Vec::new());
        }
        colour[p] = c as u32;
        classes[c].push(p as u32);
    }
    classes
}

/// Wavefront levels of the node order: `level(v) = 1 + max level(u)` over neighbours `u < v`
/// (0 without such neighbours). Every edge joins two different levels, so the nodes of one level
/// can be processed at the same time with exactly the result of processing all nodes in index order
/// (each node only depends on the nodes before it through its edges). On a lexicographic grid the
/// level of `(i, j, k)` is `i + j + k`.
pub(crate) fn wavefront_levels(adj: &Adjacency) -> Vec<u32> {
    let n = adj.n_nodes();
    let mut level = vec![0u32; n];
    for v in 0..n {
        let mut l = 0;
        for inc in adj.of(v) {
            if (inc.other as usize) < v {
                l = l.max(level[inc.other as usize] + 1);
            }
        }
        level[v] = l;
    }
    level
}

/// Nodes bucketed by a level number (tree depth, wavefront index): `order` lists the nodes level by
/// level (ascending node index within a level), level `l` occupies `order[level_start[l]..level_start[l
/// + 1]]`, and `pos_of[v]` is the position of node `v` in `order`.
pub(crate) struct LevelBuckets {
    pub level_start: Vec<usize>,
    pub order: Vec<u32>,
    pub pos_of: Vec<u32>,
}

/// Bucket the nodes `0..levels.len()` by `levels[v]` (a counting sort).
pub(crate) fn bucket_by_level(levels: &[u32]) -> LevelBuckets {
    let n = levels.len();
    let n_levels = levels.iter().max().map_or(0, |&m| m as usize + 1);
    let mut level_start = vec![0usize; n_levels + 1];
    for &l in levels {
        level_start[l as usize + 1] += 1;
    }
    for k in 0..n_levels {
        level_start[k + 1] += level_start[k];
    }
    let mut fill = level_start.clone();
    let mut order = vec![0u32; n];
    let mut pos_of = vec![0u32; n];
    for (v, &l) in levels.iter().enumerate() {
        let l = l as usize;
        order[fill[l]] = v as u32;
        pos_of[v] = fill[l] as u32;
        fill[l] += 1;
    }
    LevelBuckets { level_start, order, pos_of }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::grid_edges;

    #[test]
    fn grid_gets_checkerboard_and_diagonal_wavefronts() {
        let shape = [4, 3, 2];
        let edges = grid_edges(shape).unwrap();
        let adj = Adjacency::new(24, &edges);
        let classes = colour_classes(&adj);
        assert_eq!(classes.len(), 2);
        let levels = wavefront_levels(&adj);
        for k in 0..2 {
            for j in 0..3 {
                for i in 0..4 {
                    let p = i + 4 * (j + 3 * k);
                    assert_eq!(levels[p] as usize, i + j + k);
                    let parity = (i + j + k) % 2;
                    assert!(classes[parity].contains(&(p as u32)));
                }
            }
        }
        for &[p, q] in &edges {
            assert_ne!(levels[p as usize], levels[q as usize]);
        }
    }

    #[test]
    fn adjacency_lists_both_ends() {
        let edges = [[0u32, 2], [2, 1]];
        let adj = Adjacency::new(3, &edges);
        assert_eq!(adj.of(0), &[Incident { edge: 0, other: 2, first: true }]);
        assert_eq!(adj.of(1), &[Incident { edge: 1, other: 2, first: false }]);
        assert_eq!(
            adj.of(2),
            &[Incident { edge: 0, other: 0, first: false }, Incident { edge: 1, other: 1, first: true }]
        );
    }
}
