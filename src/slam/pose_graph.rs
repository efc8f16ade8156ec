//! Pose-graph optimisation over keyframes (paper §III-E): odometry edges between consecutive
//! keyframes, loop edges from verified loop closures, Levenberg–Marquardt on SE(3) (maps with
//! metric depth) or Sim(3) (monocular maps, whose scale drifts), and the corrections ΔT_i that
//! [`correct_gaussians`] carries into the map (Eqs. 14–15).
//!
//! Nodes are world-from-camera similarities `T_wi`. An edge (i, j) measures `Z_ij = T_wi⁻¹ T_wj`
//! (camera j seen from camera i); its residual is `r = Log(Z_ij⁻¹ T_wi⁻¹ T_wj)`, ordered
//! (ρ, θ, σ) as [`Sim3::exp`]. Nodes are perturbed on the right, `T_wi Exp(δ_i)`, so that
//!
//! ```text
//! ∂r/∂δ_j = J_r⁻¹(r),   ∂r/∂δ_i = −J_r⁻¹(r) Ad(T_wj⁻¹ T_wi),   J_r⁻¹(r) ≈ I + ½ ad(r)
//! ```
//!
//! (first order in r: residuals are small near a solution, and LM evaluates the cost exactly,
//! so only real decreases are accepted). SE(3) graphs are the same with σ neither measured nor
//! optimised (six unknowns a node).
//!
//! Solver: no Rust crate was taken. factrs and tiny-solver are maintained, but each pulls in a
//! full linear-algebra stack (faer / nalgebra) for graphs of tens to a few hundred keyframes,
//! and neither has Sim(3) in our tangent convention. The normal equations here are solved by a
//! profile (envelope) Cholesky: keyframes are numbered in time, so odometry edges make a band
//! and a loop edge lengthens only the rows of its later keyframe; fill-in stays inside that
//! envelope, so a chain with a few loops costs far less than a dense factorisation.

// Index loops over the 7 × 7 blocks read as the equations they implement.
#![allow(clippy::needless_range_loop)]

use glam::{DMat3, DVec3};

use crate::geometry::{hat, Se3, Sim3};
use crate::splat::Gaussian;

/// The group the graph's poses live in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    /// Rigid poses: maps whose depth is metric (a sensor's, a metric prior's).
    Se3,
    /// Similarities: monocular maps, known up to a scale that drifts along the trajectory.
    Sim3,
}

impl Group {
    /// Unknowns per node.
    pub fn dof(self) -> usize {
        match self {
            Group::Se3 => 6,
            Group::Sim3 => 7,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EdgeKind {
    /// Between consecutive keyframes, from their locally optimised poses: trusted as given.
    Odometry,
    /// From a verified loop closure: rejected when, optimised with the rest of the graph, it
    /// still disagrees with it.
    Loop,
}

/// A relative-pose constraint `Z = T_w,from⁻¹ T_w,to`.
#[derive(Clone, Debug)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    pub measurement: Sim3,
    /// Inverse covariance of the residual (ρ, θ, σ); under SE(3) the σ row and column are
    /// unused.
    pub information: [[f64; 7]; 7],
    pub kind: EdgeKind,
}

impl Edge {
    /// An edge with a diagonal information: `1/σ²` for translation (m), rotation (rad) and
    /// log-scale.
    pub fn new(
        from: usize,
        to: usize,
        measurement: Sim3,
        sigmas: (f64, f64, f64),
        kind: EdgeKind,
    ) -> Self {
        let mut information = [[0.0; 7]; 7];
        for (k, row) in information.iter_mut().enumerate() {
            let s = match k {
                0..=2 => sigmas.0,
                3..=5 => sigmas.1,
                _ => sigmas.2,
            };
            row[k] = 1.0 / (s * s).max(1e-300);
        }
        Self {
            from,
            to,
            measurement,
            information,
            kind,
        }
    }
}

/// Levenberg–Marquardt settings.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PoseGraphOptions {
    pub max_iterations: usize,
    /// Initial damping, relative to the diagonal of the normal equations (Marquardt).
    pub initial_lambda: f64,
    /// A loop edge whose squared Mahalanobis residual exceeds this after optimisation is an
    /// outlier: the worst one is rejected and the graph optimised again without it, until
    /// none is left. `None`: the χ² 99.9 % quantile for the group's degrees of freedom
    /// (22.46 for SE(3)'s 6, 24.32 for Sim(3)'s 7).
    ///
    /// Not a robust kernel: a true loop after long drift starts with a residual of many
    /// standard deviations of its own measurement (the chain's, not the loop's, is what has
    /// drifted), and a kernel would discount exactly the edges that matter. Least squares
    /// spreads a true loop's discrepancy along the chain within the odometry's information,
    /// while a false one stays far off.
    pub outlier_chi2: Option<f64>,
    /// Stop when a step changes the cost by less than this fraction.
    pub relative_tolerance: f64,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            initial_lambda: 1e-4,
            outlier_chi2: None,
            relative_tolerance: 1e-10,
        }
    }
}

#[derive(Clone, Debug)]
pub struct PoseGraph {
    pub group: Group,
    poses: Vec<Sim3>,
    fixed: Vec<bool>,
    edges: Vec<Edge>,
}

/// What [`PoseGraph::optimize`] found.
#[derive(Clone, Debug)]
pub struct Optimized {
    /// The optimised world-from-camera poses.
    pub poses: Vec<Sim3>,
    /// `ΔT_i = T'_wi T_wi⁻¹`: what moved each node (and must move what it spawned).
    pub corrections: Vec<Sim3>,
    /// Indices (into the graph's edges) of the loop edges rejected as outliers.
    pub rejected: Vec<usize>,
    pub iterations: usize,
    pub initial_cost: f64,
    pub final_cost: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoseGraphError {
    #[error("edge {edge} joins node {node}, but the graph has {nodes} nodes")]
    NoSuchNode {
        edge: usize,
        node: usize,
        nodes: usize,
    },
    #[error("no node is fixed: the graph's gauge (its frame, and its scale under Sim(3)) is free")]
    NoFixedNode,
    #[error("node {0} is free but no chain of edges ties it to a fixed node")]
    Unconstrained(usize),
    #[error("the normal equations are singular")]
    Singular,
    #[error("a pose or measurement is not finite")]
    NotFinite,
}

impl PoseGraph {
    pub fn new(group: Group) -> Self {
        Self {
            group,
            poses: Vec::new(),
            fixed: Vec::new(),
            edges: Vec::new(),
        }
    }

    /// Adds a node (a keyframe's world-from-camera pose); `fixed` nodes do not move (at least
    /// one must be: the first keyframe, as the map's frame and scale). Returns its index.
    pub fn add_node(&mut self, pose: Sim3, fixed: bool) -> usize {
        let pose = match self.group {
            Group::Se3 => Sim3::new(pose.rotation, pose.translation, 1.0),
            Group::Sim3 => pose,
        };
        self.poses.push(pose);
        self.fixed.push(fixed);
        self.poses.len() - 1
    }

    /// Adds an edge; returns its index. Under SE(3) a measurement's scale is ignored.
    pub fn add_edge(&mut self, mut edge: Edge) -> usize {
        if self.group == Group::Se3 {
            edge.measurement.scale = 1.0;
        }
        self.edges.push(edge);
        self.edges.len() - 1
    }

    pub fn poses(&self) -> &[Sim3] {
        &self.poses
    }

    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// Odometry edges between consecutive nodes, measured from their current poses (the
    /// locally optimised keyframes), each with the same `sigmas`.
    pub fn chain_odometry(&mut self, sigmas: (f64, f64, f64)) {
        for i in 1..self.poses.len() {
            let z = self.poses[i - 1].inverse() * self.poses[i];
            self.add_edge(Edge::new(i - 1, i, z, sigmas, EdgeKind::Odometry));
        }
    }

    /// The edge's residual at `poses`.
    fn residual(&self, e: &Edge, poses: &[Sim3]) -> [f64; 7] {
        let mut r = (e.measurement.inverse() * poses[e.from].inverse() * poses[e.to]).log();
        if self.group == Group::Se3 {
            r[6] = 0.0;
        }
        r
    }

    /// Squared Mahalanobis norm `rᵀ Ω r` over the group's coordinates.
    fn chi2(&self, e: &Edge, r: &[f64; 7]) -> f64 {
        let d = self.group.dof();
        let mut s = 0.0;
        for a in 0..d {
            for b in 0..d {
                s += r[a] * e.information[a][b] * r[b];
            }
        }
        s
    }

    fn cost(&self, poses: &[Sim3], active: &[bool]) -> f64 {
        self.edges
            .iter()
            .zip(active)
            .filter(|(_, &a)| a)
            .map(|(e, _)| self.chi2(e, &self.residual(e, poses)))
            .sum()
    }

    /// Every free node must be tied to a fixed one through active edges (else its pose is
    /// undetermined).
    fn check_connected(&self, active: &[bool]) -> Result<(), PoseGraphError> {
        let n = self.poses.len();
        let mut reached = self.fixed.clone();
        let mut stack: Vec<usize> = (0..n).filter(|&i| reached[i]).collect();
        let mut adjacent = vec![Vec::new(); n];
        for (e, _) in self.edges.iter().zip(active).filter(|(_, &a)| a) {
            adjacent[e.from].push(e.to);
            adjacent[e.to].push(e.from);
        }
        while let Some(i) = stack.pop() {
            for &j in &adjacent[i] {
                if !reached[j] {
                    reached[j] = true;
                    stack.push(j);
                }
            }
        }
        match reached.iter().position(|r| !r) {
            Some(i) => Err(PoseGraphError::Unconstrained(i)),
            None => Ok(()),
        }
    }

    fn check(&self) -> Result<(), PoseGraphError> {
        let n = self.poses.len();
        for (k, e) in self.edges.iter().enumerate() {
            for node in [e.from, e.to] {
                if node >= n {
                    return Err(PoseGraphError::NoSuchNode {
                        edge: k,
                        node,
                        nodes: n,
                    });
                }
            }
            let m = e.measurement;
            let finite = m.translation.is_finite()
                && m.rotation.is_finite()
                && m.scale.is_finite()
                && m.scale > 0.0
                && e.information.iter().flatten().all(|v| v.is_finite());
            if !finite {
                return Err(PoseGraphError::NotFinite);
            }
        }
        if self.poses.iter().any(|p| {
            !(p.translation.is_finite() && p.rotation.is_finite() && p.scale.is_finite())
                || p.scale <= 0.0
        }) {
            return Err(PoseGraphError::NotFinite);
        }
        if n > 0 && !self.fixed.iter().any(|&f| f) {
            return Err(PoseGraphError::NoFixedNode);
        }
        Ok(())
    }

    /// Levenberg–Marquardt over the free nodes; then, while some loop edge still disagrees
    /// by more than `outlier_chi2`, the worst is rejected and the graph optimised again
    /// (from the input poses: an outlier may have pulled the last pass far) without it.
    pub fn optimize(&self, opts: &PoseGraphOptions) -> Result<Optimized, PoseGraphError> {
        self.check()?;
        let mut active = vec![true; self.edges.len()];
        self.check_connected(&active)?;
        let initial_cost = self.cost(&self.poses, &active);
        let mut rejected = Vec::new();
        let mut iterations = 0;
        let limit = opts.outlier_chi2.unwrap_or(match self.group {
            Group::Se3 => 22.46,
            Group::Sim3 => 24.32,
        });
        let poses = loop {
            let (poses, it) = self.levenberg_marquardt(&self.poses, &active, opts)?;
            iterations += it;
            let worst = self
                .edges
                .iter()
                .enumerate()
                .filter(|(k, e)| active[*k] && e.kind == EdgeKind::Loop)
                .map(|(k, e)| (k, self.chi2(e, &self.residual(e, &poses))))
                .filter(|(_, chi2)| *chi2 > limit)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match worst {
                Some((k, _)) => {
                    active[k] = false;
                    rejected.push(k);
                }
                None => break poses,
            }
        };
        rejected.sort_unstable();
        let final_cost = self.cost(&poses, &active);
        let corrections = poses
            .iter()
            .zip(&self.poses)
            .map(|(new, old)| *new * old.inverse())
            .collect();
        Ok(Optimized {
            poses,
            corrections,
            rejected,
            iterations,
            initial_cost,
            final_cost,
        })
    }

    /// Index of each node's first unknown, `None` for fixed nodes; and the unknowns' count.
    fn layout(&self) -> (Vec<Option<usize>>, usize) {
        let d = self.group.dof();
        let mut next = 0;
        let index = self
            .fixed
            .iter()
            .map(|&f| {
                (!f).then(|| {
                    next += d;
                    next - d
                })
            })
            .collect();
        (index, next)
    }

    fn levenberg_marquardt(
        &self,
        start: &[Sim3],
        active: &[bool],
        opts: &PoseGraphOptions,
    ) -> Result<(Vec<Sim3>, usize), PoseGraphError> {
        let d = self.group.dof();
        let (index, n) = self.layout();
        let mut poses = start.to_vec();
        if n == 0 {
            return Ok((poses, 0));
        }
        let mut cost = self.cost(&poses, active);
        let mut lambda = opts.initial_lambda;
        let mut iterations = 0;
        while iterations < opts.max_iterations {
            iterations += 1;
            let (h, g) = self.normal_equations(&poses, active, &index, n);
            let mut improved = false;
            while lambda < 1e12 {
                let mut damped = h.clone();
                for i in 0..n {
                    damped.add(i, i, lambda * h.get(i, i).max(1e-12));
                }
                // A numerically singular damped system is a failed step: damp more.
                let Ok(step) = damped.solve(&g.iter().map(|v| -v).collect::<Vec<_>>()) else {
                    lambda *= 4.0;
                    continue;
                };
                let candidate: Vec<Sim3> = poses
                    .iter()
                    .zip(&index)
                    .map(|(p, ix)| match ix {
                        None => *p,
                        Some(i) => {
                            let mut xi = [0.0; 7];
                            xi[..d].copy_from_slice(&step[*i..*i + d]);
                            *p * Sim3::exp(xi)
                        }
                    })
                    .collect();
                let new_cost = self.cost(&candidate, active);
                if new_cost.is_finite() && new_cost < cost {
                    let done = cost - new_cost <= opts.relative_tolerance * cost.max(1e-300);
                    poses = candidate;
                    cost = new_cost;
                    lambda = (lambda / 3.0).max(1e-12);
                    improved = !done;
                    break;
                }
                lambda *= 4.0;
            }
            if !improved {
                break;
            }
        }
        Ok((poses, iterations))
    }

    /// `H = Σ Jᵀ Ω J`, `g = Σ Jᵀ Ω r` over the active edges, in the free nodes' unknowns.
    fn normal_equations(
        &self,
        poses: &[Sim3],
        active: &[bool],
        index: &[Option<usize>],
        n: usize,
    ) -> (ProfileMatrix, Vec<f64>) {
        let d = self.group.dof();
        let mut h = ProfileMatrix::new(n);
        // The envelope: each row's first column is that of the earliest node it shares an
        // edge with.
        for (e, _) in self.edges.iter().zip(active).filter(|(_, &a)| a) {
            if let (Some(a), Some(b)) = (index[e.from], index[e.to]) {
                let (lo, hi) = (a.min(b), a.max(b));
                for row in hi..hi + d {
                    h.reach(row, lo);
                }
            }
        }
        for &a in index.iter().flatten() {
            for row in a..a + d {
                h.reach(row, a);
            }
        }
        h.allocate();
        let mut g = vec![0.0; n];
        for (e, _) in self.edges.iter().zip(active).filter(|(_, &a)| a) {
            let r = self.residual(e, poses);
            let (ji, jj) = edge_jacobians(&poses[e.from], &poses[e.to], &r);
            let blocks = [(index[e.from], ji), (index[e.to], jj)];
            // ΩJ for each side, over the group's coordinates.
            let omega_j = |j: &[[f64; 7]; 7]| {
                let mut m = [[0.0; 7]; 7];
                for a in 0..d {
                    for c in 0..d {
                        m[a][c] = (0..d).map(|b| e.information[a][b] * j[b][c]).sum();
                    }
                }
                m
            };
            for (ia, ja) in &blocks {
                let Some(ia) = ia else { continue };
                let oja = omega_j(ja);
                for c in 0..d {
                    g[ia + c] += (0..d).map(|a| oja[a][c] * r[a]).sum::<f64>();
                }
                for (ib, jb) in &blocks {
                    let Some(ib) = ib else { continue };
                    let ojb = omega_j(jb);
                    for c1 in 0..d {
                        for c2 in 0..d {
                            let (row, col) = (ia + c1, ib + c2);
                            if col > row {
                                continue;
                            }
                            let v: f64 = (0..d).map(|a| ja[a][c1] * ojb[a][c2]).sum();
                            h.add(row, col, v);
                        }
                    }
                }
            }
        }
        (h, g)
    }
}

/// `∂r/∂δ_i` and `∂r/∂δ_j` for `r = Log(Z⁻¹ T_i⁻¹ T_j)` (module docs).
fn edge_jacobians(ti: &Sim3, tj: &Sim3, r: &[f64; 7]) -> ([[f64; 7]; 7], [[f64; 7]; 7]) {
    let mut jr_inv = ad(r);
    for (k, row) in jr_inv.iter_mut().enumerate() {
        for v in row.iter_mut() {
            *v *= 0.5;
        }
        row[k] += 1.0;
    }
    let adj = adjoint(&(tj.inverse() * *ti));
    let mut ji = [[0.0; 7]; 7];
    for a in 0..7 {
        for c in 0..7 {
            ji[a][c] = -(0..7).map(|b| jr_inv[a][b] * adj[b][c]).sum::<f64>();
        }
    }
    (ji, jr_inv)
}

fn put3(m: &mut [[f64; 7]; 7], row: usize, col: usize, b: DMat3) {
    for r in 0..3 {
        for c in 0..3 {
            m[row + r][col + c] = b.col(c)[r];
        }
    }
}

/// `Ad(T)` on sim(3) (ρ, θ, σ): `T Exp(ξ) T⁻¹ = Exp(Ad(T) ξ)`, with
/// `Ad = [[sR, [t]× R, −t], [0, R, 0], [0, 0, 1]]`.
pub fn adjoint(t: &Sim3) -> [[f64; 7]; 7] {
    let r = DMat3::from_quat(t.rotation);
    let mut m = [[0.0; 7]; 7];
    put3(&mut m, 0, 0, r * t.scale);
    put3(&mut m, 0, 3, hat(t.translation) * r);
    put3(&mut m, 3, 3, r);
    for k in 0..3 {
        m[k][6] = -t.translation[k];
    }
    m[6][6] = 1.0;
    m
}

/// `ad(ξ)` on sim(3): the Lie bracket `[ξ, ·]`, with
/// `ad = [[[θ]× + σI, [ρ]×, −ρ], [0, [θ]×, 0], [0, 0, 0]]`.
pub fn ad(xi: &[f64; 7]) -> [[f64; 7]; 7] {
    let rho = DVec3::new(xi[0], xi[1], xi[2]);
    let theta = DVec3::new(xi[3], xi[4], xi[5]);
    let mut m = [[0.0; 7]; 7];
    put3(&mut m, 0, 0, hat(theta) + DMat3::IDENTITY * xi[6]);
    put3(&mut m, 0, 3, hat(rho));
    put3(&mut m, 3, 3, hat(theta));
    for k in 0..3 {
        m[k][6] = -rho[k];
    }
    m
}

/// A symmetric positive-definite matrix stored by rows of its lower triangle, each from its
/// first non-zero column to the diagonal (the envelope). Cholesky keeps the envelope.
#[derive(Clone)]
struct ProfileMatrix {
    first: Vec<usize>,
    start: Vec<usize>,
    values: Vec<f64>,
}

impl ProfileMatrix {
    fn new(n: usize) -> Self {
        Self {
            first: (0..n).collect(),
            start: Vec::new(),
            values: Vec::new(),
        }
    }

    /// Widens row `row`'s envelope to reach column `col`.
    fn reach(&mut self, row: usize, col: usize) {
        self.first[row] = self.first[row].min(col);
    }

    fn allocate(&mut self) {
        let mut at = 0;
        self.start = self
            .first
            .iter()
            .enumerate()
            .map(|(i, &f)| {
                let s = at;
                at += i - f + 1;
                s
            })
            .collect();
        self.values = vec![0.0; at];
    }

    fn slot(&self, row: usize, col: usize) -> usize {
        debug_assert!(
            col <= row && col >= self.first[row],
            "({row}, {col}) outside the envelope"
        );
        self.start[row] + col - self.first[row]
    }

    fn get(&self, row: usize, col: usize) -> f64 {
        self.values[self.slot(row, col)]
    }

    fn add(&mut self, row: usize, col: usize, v: f64) {
        let s = self.slot(row, col);
        self.values[s] += v;
    }

    /// Solves `A x = b` by Cholesky within the envelope.
    fn solve(&self, b: &[f64]) -> Result<Vec<f64>, PoseGraphError> {
        let n = self.first.len();
        let mut l = self.clone();
        for i in 0..n {
            let fi = l.first[i];
            for j in fi..=i {
                let fj = l.first[j];
                let lo = fi.max(fj);
                let (si, sj) = (l.start[i], l.start[j]);
                let mut s = l.values[si + j - fi];
                for k in lo..j {
                    s -= l.values[si + k - fi] * l.values[sj + k - fj];
                }
                if i == j {
                    if !(s > 0.0 && s.is_finite()) {
                        return Err(PoseGraphError::Singular);
                    }
                    l.values[si + i - fi] = s.sqrt();
                } else {
                    l.values[si + j - fi] = s / l.values[sj + j - fj];
                }
            }
        }
        // L y = b, then Lᵀ x = y.
        let mut y = b.to_vec();
        for i in 0..n {
            let fi = l.first[i];
            let mut s = y[i];
            for k in fi..i {
                s -= l.get(i, k) * y[k];
            }
            y[i] = s / l.get(i, i);
        }
        for i in (0..n).rev() {
            y[i] /= l.get(i, i);
            let fi = l.first[i];
            let yi = y[i];
            for k in fi..i {
                y[k] -= l.get(i, k) * yi;
            }
        }
        Ok(y)
    }
}

/// A keyframe's camera-from-world pose after its world-from-camera pose `T_wi` was corrected
/// by `ΔT` (Eq. 14: `T'_wi = ΔT T_wi`). Under Sim(3) the corrected pose has a scale; a camera
/// sees the same image of a scene scaled about its centre, so the rigid camera keeps the
/// corrected centre and orientation (what it sees is `s` times as far, as the Gaussians it
/// spawned are `s` times as large).
pub fn corrected_camera(t_cw: &Se3, correction: &Sim3) -> Se3 {
    let t_wc = *correction * Sim3::from_se3(&t_cw.inverse());
    Se3::new(t_wc.rotation, t_wc.translation).inverse()
}

/// Moves every Gaussian with the correction of the keyframe that spawned it (Eq. 15:
/// `μ' = ΔR μ + Δt`, `R' = ΔR R`; under Sim(3) also `μ' = s ΔR μ + Δt` and its scales times
/// `s`), so that each stays where its keyframe saw it. `keyframe_of[i]` is Gaussian i's
/// keyframe (`GaussianMap::keyframes`).
pub fn correct_gaussians(gaussians: &mut [Gaussian], keyframe_of: &[u32], corrections: &[Sim3]) {
    assert_eq!(gaussians.len(), keyframe_of.len());
    for (g, &k) in gaussians.iter_mut().zip(keyframe_of) {
        let c = &corrections[k as usize];
        let mean = c.transform_point(DVec3::from(g.mean.map(f64::from)));
        g.mean = mean.as_vec3().to_array();
        let [x, y, z, w] = g.rotation.map(f64::from);
        let q = c.rotation * glam::DQuat::from_xyzw(x, y, z, w);
        g.rotation = [q.x as f32, q.y as f32, q.z as f32, q.w as f32];
        let ds = c.scale.ln() as f32;
        for s in &mut g.log_scale {
            *s += ds;
        }
    }
}

#[cfg(test)]
mod tests;
