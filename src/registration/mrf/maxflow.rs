//! Max-flow / min-cut by the Boykov–Kolmogorov algorithm (Y. Boykov, V. Kolmogorov, "An experimental
//! comparison of min-cut/max-flow algorithms for energy minimization in vision", IEEE PAMI 26(9),
//! 2004): two search trees grown from the source and the sink, augmentation along the path where
//! they meet, and adoption of the orphans it creates. Trees are reused between augmentations, which
//! makes it fast on the sparse grid-like graphs of expansion moves. Written from the paper.
//!
//! Capacities are `f64`. Terminal capacities may have any finite sign (a constant is moved into the
//! flow value); edge capacities must be finite and ≥ 0.
//!
//! ```
//! use atlasmorph::registration::mrf::maxflow::Graph;
//! let mut g = Graph::new(2);
//! g.add_tweights(0, 3.0, 0.0).unwrap(); // s → 0 (3)
//! g.add_tweights(1, 0.0, 2.0).unwrap(); // 1 → t (2)
//! g.add_edge(0, 1, 5.0, 0.0).unwrap(); // 0 → 1 (5)
//! assert_eq!(g.maxflow(), 2.0);
//! assert!(!g.in_sink_segment(0));
//! ```

use std::collections::VecDeque;

const NO_PARENT: u32 = u32::MAX;
const TERMINAL: u32 = u32::MAX - 1;
const ORPHAN: u32 = u32::MAX - 2;
const NO_ARC: u32 = u32::MAX;
const INFINITE_D: u32 = u32::MAX;

/// Errors building a flow graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MaxflowError {
    /// A node index is out of range.
    #[error("max-flow: node {node} does not exist (the graph has {n_nodes} nodes)")]
    NodeOutOfRange {
        /// The index given.
        node: usize,
        /// Number of nodes.
        n_nodes: usize,
    },
    /// A capacity is negative (edges only), NaN or infinite.
    #[error("max-flow: capacity {value} is invalid (edge capacities must be finite and ≥ 0)")]
    BadCapacity {
        /// The value given.
        value: f64,
    },
    /// Too many arcs for `u32` arc indices.
    #[error("max-flow: too many edges")]
    TooManyArcs,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    /// First outgoing arc.
    first: u32,
    /// Arc to the parent in its search tree, or TERMINAL / ORPHAN / NO_PARENT.
    parent: u32,
    /// Distance to the terminal (valid when `ts` is recent).
    dist: u32,
    /// Tree membership (meaningful when `parent != NO_PARENT`).
    is_sink: bool,
    /// Queued in the active list.
    active: bool,
    /// Time stamp of `dist`.
    ts: u64,
    /// Residual terminal capacity: > 0 from the source, < 0 to the sink.
    tr_cap: f64,
}

#[derive(Debug, Clone, Copy)]
struct Arc {
    head: u32,
    next: u32,
    r_cap: f64,
}

/// A flow network with a source and a sink; arcs come in sister pairs (`a ^ 1`).
#[derive(Debug, Clone, Default)]
pub struct Graph {
    nodes: Vec<Node>,
    arcs: Vec<Arc>,
    flow: f64,
    active: VecDeque<u32>,
    orphans: VecDeque<u32>,
    time: u64,
}

const FREE_NODE: Node =
    Node { first: NO_ARC, parent: NO_PARENT, dist: 0, is_sink: false, active: false, ts: 0, tr_cap: 0.0 };

impl Graph {
    /// A graph of `n_nodes` nodes with no edges and zero terminal capacities.
    pub fn new(n_nodes: usize) -> Self {
        let mut g = Self::default();
        g.reset(n_nodes);
        g
    }

    /// Clear the graph to `n_nodes` unconnected nodes, keeping the allocated memory.
    pub fn reset(&mut self, n_nodes: usize) {
        self.nodes.clear();
        self.nodes.resize(n_nodes, FREE_NODE);
        self.arcs.clear();
        self.flow = 0.0;
        self.active.clear();
        self.orphans.clear();
        self.time = 0;
    }

    /// Reserve room for `n_edges` more edges.
    pub fn reserve_edges(&mut self, n_edges: usize) {
        self.arcs.reserve(2 * n_edges);
    }

    /// Number of nodes.
    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    fn check_node(&self, node: usize) -> Result<(), MaxflowError> {
        if node < self.nodes.len() {
            Ok(())
        } else {
            Err(MaxflowError::NodeOutOfRange { node, n_nodes: self.nodes.len() })
        }
    }

    /// Add terminal capacities `source → node` (paid when `node` ends on the sink side) and
    /// `node → sink` (paid when it ends on the source side). Calls accumulate.
    pub fn add_tweights(&mut self, node: usize, cap_source: f64, cap_sink: f64) -> Result<(), MaxflowError> {
        self.check_node(node)?;
        for value in [cap_source, cap_sink] {
            if !value.is_finite() {
                return Err(MaxflowError::BadCapacity { value });
            }
        }
        let (mut cs, mut ct) = (cap_source, cap_sink);
        let delta = self.nodes[node].tr_cap;
        if delta > 0.0 {
            cs += delta;
        } else {
            ct -= delta;
        }
        self.flow += cs.min(ct);
        self.nodes[node].tr_cap = cs - ct;
        Ok(())
    }

    /// Add an edge `i → j` with capacity `cap` and `j → i` with capacity `rev_cap`.
    pub fn add_edge(&mut self, i: usize, j: usize, cap: f64, rev_cap: f64) -> Result<(), MaxflowError> {
        self.check_node(i)?;
        self.check_node(j)?;
        for value in [cap, rev_cap] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(MaxflowError::BadCapacity { value });
            }
        }
        let a = self.arcs.len();
        if a + 2 >= NO_ARC as usize - 2 {
            return Err(MaxflowError::TooManyArcs);
        }
        self.arcs.push(Arc { head: j as u32, next: self.nodes[i].first, r_cap: cap });
        self.nodes[i].first = a as u32;
        self.arcs.push(Arc { head: i as u32, next: self.nodes[j].first, r_cap: rev_cap });
        self.nodes[j].first = a as u32 + 1;
        Ok(())
    }

    /// After [`Graph::maxflow`]: true when `node` is on the sink side of the minimum cut found. Nodes
    /// that could go either way are reported on the source side.
    pub fn in_sink_segment(&self, node: usize) -> bool {
        self.nodes.get(node).is_some_and(|n| n.parent != NO_PARENT && n.is_sink)
    }

    fn set_active(&mut self, i: u32) {
        let n = &mut self.nodes[i as usize];
        if !n.active {
            n.active = true;
            self.active.push_back(i);
        }
    }

    fn next_active(&mut self) -> Option<u32> {
        while let Some(i) = self.active.pop_front() {
            let n = &mut self.nodes[i as usize];
            n.active = false;
            if n.parent != NO_PARENT {
                return Some(i);
            }
        }
        None
    }

    fn set_orphan_front(&mut self, i: u32) {
        self.nodes[i as usize].parent = ORPHAN;
        self.orphans.push_front(i);
    }

    fn set_orphan_rear(&mut self, i: u32) {
        self.nodes[i as usize].parent = ORPHAN;
        self.orphans.push_back(i);
    }

    /// Compute the maximum flow (= the minimum cut value, including the constants moved out of the
    /// terminal capacities). Call once after building the graph.
    pub fn maxflow(&mut self) -> f64 {
        self.active.clear();
        self.orphans.clear();
        self.time = 0;
        for i in 0..self.nodes.len() {
            let n = &mut self.nodes[i];
            n.ts = 0;
            n.dist = 1;
            if n.tr_cap > 0.0 {
                n.is_sink = false;
                n.parent = TERMINAL;
            } else if n.tr_cap < 0.0 {
                n.is_sink = true;
                n.parent = TERMINAL;
            } else {
                n.parent = NO_PARENT;
                continue;
            }
            self.set_active(i as u32);
        }

        let mut current: Option<u32> = None;
        loop {
            let i = match current.take() {
                Some(i) => {
                    self.nodes[i as usize].active = false;
                    if self.nodes[i as usize].parent == NO_PARENT {
                        self.next_active()
                    } else {
                        Some(i)
                    }
                }
                None => self.next_active(),
            };
            let Some(i) = i else { break };
            let mid = self.grow(i);
            self.time += 1;
            if mid != NO_ARC {
                // Keep `i` as the current node: it may have more paths to offer.
                self.nodes[i as usize].active = true;
                current = Some(i);
                self.augment(mid);
                while let Some(o) = self.orphans.pop_front() {
                    if self.nodes[o as usize].is_sink {
                        self.adopt_sink_orphan(o);
                    } else {
                        self.adopt_source_orphan(o);
                    }
                }
            }
        }
        self.flow
    }

    /// Grow the tree of `i` by one node's neighbourhood; returns the S → T arc where the trees meet.
    fn grow(&mut self, i: u32) -> u32 {
        let ni = self.nodes[i as usize];
        let mut a = ni.first;
        while a != NO_ARC {
            let arc = self.arcs[a as usize];
            let residual = if ni.is_sink { self.arcs[(a ^ 1) as usize].r_cap } else { arc.r_cap };
            if residual > 0.0 {
                let j = arc.head as usize;
                let nj = self.nodes[j];
                if nj.parent == NO_PARENT {
                    let n = &mut self.nodes[j];
                    n.is_sink = ni.is_sink;
                    n.parent = a ^ 1;
                    n.ts = ni.ts;
                    n.dist = ni.dist + 1;
                    self.set_active(j as u32);
                } else if nj.is_sink != ni.is_sink {
                    return if ni.is_sink { a ^ 1 } else { a };
                } else if nj.ts <= ni.ts && nj.dist > ni.dist {
                    // A shorter path to the terminal through `i`.
                    let n = &mut self.nodes[j];
                    n.parent = a ^ 1;
                    n.ts = ni.ts;
                    n.dist = ni.dist + 1;
                }
            }
            a = arc.next;
        }
        NO_ARC
    }

    /// Push the bottleneck flow along source → … → tail(mid) → head(mid) → … → sink.
    fn augment(&mut self, mid: u32) {
        let mut b = self.arcs[mid as usize].r_cap;
        let mut i = self.arcs[(mid ^ 1) as usize].head;
        loop {
            let a = self.nodes[i as usize].parent;
            if a == TERMINAL {
                break;
            }
            b = b.min(self.arcs[(a ^ 1) as usize].r_cap);
            i = self.arcs[a as usize].head;
        }
        b = b.min(self.nodes[i as usize].tr_cap);
        i = self.arcs[mid as usize].head;
        loop {
            let a = self.nodes[i as usize].parent;
            if a == TERMINAL {
                break;
            }
            b = b.min(self.arcs[a as usize].r_cap);
            i = self.arcs[a as usize].head;
        }
        b = b.min(-self.nodes[i as usize].tr_cap);

        self.arcs[(mid ^ 1) as usize].r_cap += b;
        self.arcs[mid as usize].r_cap -= b;
        i = self.arcs[(mid ^ 1) as usize].head;
        loop {
            let a = self.nodes[i as usize].parent;
            if a == TERMINAL {
                break;
            }
            self.arcs[a as usize].r_cap += b;
            self.arcs[(a ^ 1) as usize].r_cap -= b;
            if self.arcs[(a ^ 1) as usize].r_cap <= 0.0 {
                self.set_orphan_front(i);
            }
            i = self.arcs[a as usize].head;
        }
        self.nodes[i as usize].tr_cap -= b;
        if self.nodes[i as usize].tr_cap <= 0.0 {
            self.set_orphan_front(i);
        }
        i = self.arcs[mid as usize].head;
        loop {
            let a = self.nodes[i as usize].parent;
            if a == TERMINAL {
                break;
            }
            self.arcs[(a ^ 1) as usize].r_cap += b;
            self.arcs[a as usize].r_cap -= b;
            if self.arcs[a as usize].r_cap <= 0.0 {
                self.set_orphan_front(i);
            }
            i = self.arcs[a as usize].head;
        }
        self.nodes[i as usize].tr_cap += b;
        if self.nodes[i as usize].tr_cap >= 0.0 {
            self.set_orphan_front(i);
        }
        self.flow += b;
    }

    /// Distance from `j` to its tree's terminal, or `INFINITE_D` when `j` hangs from an orphan;
    /// caches distances along the way with the current time stamp.
    fn origin_distance(&mut self, j: u32) -> u32 {
        let mut d: u32 = 0;
        let mut k = j;
        loop {
            let nk = self.nodes[k as usize];
            if nk.ts == self.time {
                d += nk.dist;
                break;
            }
            let a = nk.parent;
            d += 1;
            if a == TERMINAL {
                let n = &mut self.nodes[k as usize];
                n.ts = self.time;
                n.dist = 1;
                break;
            }
            if a == ORPHAN || a == NO_PARENT {
                return INFINITE_D;
            }
            k = self.arcs[a as usize].head;
        }
        // Mark the path from j with its distances.
        let mut dd = d;
        let mut k = j;
        while self.nodes[k as usize].ts != self.time {
            let n = &mut self.nodes[k as usize];
            n.ts = self.time;
            n.dist = dd;
            dd -= 1;
            k = self.arcs[n.parent as usize].head;
        }
        d
    }

    fn adopt_source_orphan(&mut self, i: u32) {
        self.adopt(i, false);
    }

    fn adopt_sink_orphan(&mut self, i: u32) {
        self.adopt(i, true);
    }

    /// Find a new parent for orphan `i` in its tree (`sink` = T), or free it.
    fn adopt(&mut self, i: u32, sink: bool) {
        let mut best_arc = NO_ARC;
        let mut best_d = INFINITE_D;
        let mut a0 = self.nodes[i as usize].first;
        while a0 != NO_ARC {
            let arc = self.arcs[a0 as usize];
            // Residual capacity towards the terminal: j → i for S, i → j for T.
            let residual = if sink { arc.r_cap } else { self.arcs[(a0 ^ 1) as usize].r_cap };
            if residual > 0.0 {
                let j = arc.head;
                let nj = self.nodes[j as usize];
                if nj.is_sink == sink && nj.parent != NO_PARENT {
                    let d = self.origin_distance(j);
                    if d < best_d {
                        best_d = d;
                        best_arc = a0;
                    }
                }
            }
            a0 = arc.next;
        }
        if best_arc != NO_ARC {
            let n = &mut self.nodes[i as usize];
            n.parent = best_arc;
            n.ts = self.time;
            n.dist = best_d + 1;
            return;
        }
        // No parent: `i` becomes free; its tree neighbours may grow into it again, and its children
        // become orphans.
        self.nodes[i as usize].parent = NO_PARENT;
        let mut a0 = self.nodes[i as usize].first;
        while a0 != NO_ARC {
            let arc = self.arcs[a0 as usize];
            let j = arc.head;
            let nj = self.nodes[j as usize];
            if nj.is_sink == sink && nj.parent != NO_PARENT {
                let residual = if sink { arc.r_cap } else { self.arcs[(a0 ^ 1) as usize].r_cap };
                if residual > 0.0 {
                    self.set_active(j);
                }
                let a = nj.parent;
                if a != TERMINAL && a != ORPHAN && self.arcs[a as usize].head == i {
                    self.set_orphan_rear(j);
                }
            }
            a0 = arc.next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Edmonds–Karp on a dense capacity matrix (node 0 = source, n−1 = sink): the reference.
    fn edmonds_karp(mut cap: Vec<Vec<f64>>) -> f64 {
        let n = cap.len();
        let mut flow = 0.0;
        loop {
            let mut prev = vec![usize::MAX; n];
            prev[0] = 0;
            let mut queue = VecDeque::from([0usize]);
            while let Some(u) = queue.pop_front() {
                for v in 0..n {
                    if prev[v] == usize::MAX && cap[u][v] > 1e-12 {
                        prev[v] = u;
                        queue.push_back(v);
                    }
                }
            }
            if prev[n - 1] == usize::MAX {
                return flow;
            }
            let mut b = f64::INFINITY;
            let mut v = n - 1;
            while v != 0 {
                b = b.min(cap[prev[v]][v]);
                v = prev[v];
            }
            let mut v = n - 1;
            while v != 0 {
                cap[prev[v]][v] -= b;
                cap[v][prev[v]] += b;
                v = prev[v];
            }
            flow += b;
        }
    }

    /// Capacity of the cut given by the graph's segments, from the original capacities.
    fn cut_value(g: &Graph, tw: &[(f64, f64)], edges: &[(usize, usize, f64, f64)]) -> f64 {
        let mut c = 0.0;
        for (i, &(cs, ct)) in tw.iter().enumerate() {
            c += if g.in_sink_segment(i) { cs } else { ct };
        }
        for &(i, j, cap, rev) in edges {
            match (g.in_sink_segment(i), g.in_sink_segment(j)) {
                (false, true) => c += cap,
                (true, false) => c += rev,
                _ => {}
            }
        }
        c
    }

    #[test]
    fn clrs_network_has_max_flow_23() {
        // Cormen et al., Fig. 26.1: s, v1..v4, t. Inner nodes 0..3 = v1..v4.
        let mut g = Graph::new(4);
        g.add_tweights(0, 16.0, 0.0).unwrap();
        g.add_tweights(1, 13.0, 0.0).unwrap();
        g.add_tweights(2, 0.0, 20.0).unwrap();
        g.add_tweights(3, 0.0, 4.0).unwrap();
        g.add_edge(0, 2, 12.0, 0.0).unwrap();
        g.add_edge(1, 0, 4.0, 0.0).unwrap();
        g.add_edge(2, 1, 9.0, 0.0).unwrap();
        g.add_edge(1, 3, 14.0, 0.0).unwrap();
        g.add_edge(3, 2, 7.0, 0.0).unwrap();
        assert_eq!(g.maxflow(), 23.0);
        // The minimum cut is {s, v1, v2, v4} | {v3, t}.
        assert!(!g.in_sink_segment(0) && !g.in_sink_segment(1) && !g.in_sink_segment(3));
        assert!(g.in_sink_segment(2));
    }

    #[test]
    fn two_node_cuts_by_hand() {
        // s→0 = 5, 0→t = 1, s→1 = 1, 1→t = 6, 0→1 = 2: flow 1 (direct 0) + 1 (direct 1) + 2 (0→1)
        let mut g = Graph::new(2);
        g.add_tweights(0, 5.0, 1.0).unwrap();
        g.add_tweights(1, 1.0, 6.0).unwrap();
        g.add_edge(0, 1, 2.0, 0.0).unwrap();
        assert_eq!(g.maxflow(), 4.0);
        // Cut: 0 on the source side (pays 0→t = 1 and 0→1 = 2), 1 on the sink side (pays s→1 = 1).
        assert!(!g.in_sink_segment(0));
        assert!(g.in_sink_segment(1));
    }

    #[test]
    fn negative_terminal_weights_shift_the_cut_value() {
        // Node alone: in sink costs −3, in source costs 1 → min cut −3, node on the sink side.
        let mut g = Graph::new(1);
        g.add_tweights(0, -3.0, 1.0).unwrap();
        assert_eq!(g.maxflow(), -3.0);
        assert!(g.in_sink_segment(0));
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut g = Graph::new(2);
        assert_eq!(g.add_edge(0, 2, 1.0, 0.0), Err(MaxflowError::NodeOutOfRange { node: 2, n_nodes: 2 }));
        assert_eq!(g.add_edge(0, 1, -1.0, 0.0), Err(MaxflowError::BadCapacity { value: -1.0 }));
        assert!(g.add_tweights(0, f64::NAN, 0.0).is_err());
        assert!(g.add_tweights(5, 0.0, 0.0).is_err());
        assert!(!g.in_sink_segment(7));
    }

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            self.0 >> 33
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    #[test]
    fn random_graphs_match_edmonds_karp_and_the_cut_is_minimal() {
        let mut rng = Lcg(7);
        for trial in 0..300 {
            let n = 2 + rng.below(12) as usize;
            let n_edges = rng.below(3 * n as u64 + 1) as usize;
            let integer = trial % 2 == 0;
            let val = |rng: &mut Lcg, p: u64| -> f64 {
                if rng.below(100) >= p {
                    0.0
                } else if integer {
                    rng.below(10) as f64
                } else {
                    rng.below(1_000_000) as f64 / 1e5
                }
            };
            let tw: Vec<(f64, f64)> = (0..n).map(|_| (val(&mut rng, 40), val(&mut rng, 40))).collect();
            let mut edges = Vec::new();
            for _ in 0..n_edges {
                let i = rng.below(n as u64) as usize;
                let j = rng.below(n as u64) as usize;
                if i != j {
                    edges.push((i, j, val(&mut rng, 90), val(&mut rng, 50)));
                }
            }
            let mut g = Graph::new(n);
            let mut cap = vec![vec![0.0; n + 2]; n + 2];
            for (i, &(cs, ct)) in tw.iter().enumerate() {
                g.add_tweights(i, cs, ct).unwrap();
                cap[0][i + 1] += cs;
                cap[i + 1][n + 1] += ct;
            }
            for &(i, j, c, r) in &edges {
                g.add_edge(i, j, c, r).unwrap();
                cap[i + 1][j + 1] += c;
                cap[j + 1][i + 1] += r;
            }
            let want = edmonds_karp(cap);
            let got = g.maxflow();
            assert!((got - want).abs() <= 1e-9 * (1.0 + want), "trial {trial}: BK {got}, EK {want}");
            let cut = cut_value(&g, &tw, &edges);
            assert!((cut - want).abs() <= 1e-9 * (1.0 + want), "trial {trial}: cut {cut}, flow {want}");
        }
    }

    #[test]
    fn grid_graph_reuse_after_reset() {
        // A 6×6 4-connected grid, source on the left column, sink on the right column, unit edges:
        // the min cut is one column of 6 horizontal edges.
        let mut g = Graph::new(0);
        for _ in 0..2 {
            g.reset(36);
            for r in 0..6 {
                g.add_tweights(r * 6, 100.0, 0.0).unwrap();
                g.add_tweights(r * 6 + 5, 0.0, 100.0).unwrap();
                for c in 0..6 {
                    let p = r * 6 + c;
                    if c + 1 < 6 {
                        g.add_edge(p, p + 1, 1.0, 1.0).unwrap();
                    }
                    if r + 1 < 6 {
                        g.add_edge(p, p + 6, 1.0, 1.0).unwrap();
                    }
                }
            }
            assert_eq!(g.maxflow(), 6.0);
        }
    }
}
