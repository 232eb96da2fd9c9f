//! Simulation-ready finite-element models (paper "Biomechanical simulation"; issue 13): the passive
//! material, muscle activation, boundary conditions and loads that turn a (morphed) tongue mesh into a
//! model a solver runs, the CalculiX deck ([`calculix`]) and its results ([`frd`], [`results`]).
//!
//! Units inside the decks are those of the mesh: **mm, N, tonne, s**, so stresses are MPa and densities
//! tonne/mm³; the parameter structs here hold the paper's SI values (Pa, kg/m³) and convert.
//!
//! - **Passive material**: the 5-parameter Mooney–Rivlin (polynomial, N = 2) strain energy
//!   `W = Σ Cij (Ī1−3)^i (Ī2−3)^j + (J−1)²/D1` of the paper, C10 = 1037 Pa, C20 = 486 Pa, the other
//!   three 0. The paper's bulk modulus reads "K = 2.107 Pa"; we take **K = 2·10⁷ Pa** (a lost
//!   superscript: 2.107 Pa would make the tissue 1000× more compressible than shear-soft, which no
//!   tongue model uses), i.e. `D1 = 2/K`, Poisson's ratio ≈ 0.49995 at small strain.
//! - **Activation**, for CalculiX, is an *equivalent anisotropic contraction along the fibres*: the
//!   *active strain* approach (a multiplicative split `F = F_e F_a` with the isochoric active part
//!   `F_a = (1 − e) f⊗f + (1 − e)^(−1/2) (I − f⊗f)` for fibre direction `f` and contraction `e`), as
//!   used for skeletal muscle by Giantesio & Musesti and compared with the active-stress form by
//!   Giantesio, Musesti & Riccobelli, "A comparison between active strain and active stress in
//!   transversely isotropic hyperelastic materials" (J. Elasticity, 2019; arXiv:1709.04977). It is
//!   written as the thermal-expansion analogue: orthotropic expansion coefficients
//!   (`*EXPANSION, TYPE=ORTHO`, `−e` along the fibre, `(1 − e)^(−1/2) − 1` across) in a per-element
//!   `*ORIENTATION` whose first axis is the fibre, and a unit temperature rise in the step; CalculiX
//!   applies `1 + α ΔT` as the thermal stretch (the single-element test checks it). The paper itself
//!   used a Hill-type active fibre stress (ANSYS USERMAT), which CalculiX has no built-in form of.
//! - **Boundary conditions**: the nodes in contact with the mandible (front) and at the bottom are
//!   fixed (all three displacements; solid elements have no rotations), from the node sets of
//!   [`boundary`].

pub mod boundary;
pub mod calculix;
pub mod febio;
pub mod fibres;
pub mod folder;
pub mod frd;
pub mod package;
pub mod picture;
pub mod results;
pub mod run;
pub mod spec;

pub use spec::{
    Activation, Axes, ElementOrder, FeSpec, FixedSet, HexElement, MooneyRivlin, MuscleSelector, Side,
};

use crate::io::mesh_formats::MeshFormatError;

/// Errors of FE model building and running.
#[derive(Debug, thiserror::Error)]
pub enum FeError {
    /// A muscle selector names no element set of the mesh.
    #[error("no muscle '{name}' in the mesh (known: {known})")]
    UnknownMuscle {
        /// The name asked for.
        name: String,
        /// The element sets there are.
        known: String,
    },
    /// A command-line or API value does not parse.
    #[error("{0}")]
    BadValue(String),
    /// A fixed node set is missing from the mesh.
    #[error("the mesh has no node set '{0}' to fix")]
    UnknownNodeSet(String),
    /// Nothing is fixed: the static problem would be singular.
    #[error("no node is fixed (node sets {0:?} are empty)")]
    NothingFixed(Vec<String>),
    /// An activated muscle element has no fibre of its muscle to take a direction from.
    #[error("muscle {muscle}: no fibre segment between mesh nodes to orient element {cell}")]
    NoFibre {
        /// Muscle (element set) name.
        muscle: String,
        /// 0-based cell.
        cell: u32,
    },
    /// A mesh or muscle file could not be read or written.
    #[error(transparent)]
    Mesh(#[from] MeshFormatError),
    /// A file of the model folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A solver result file is not what CalculiX writes.
    #[error("{file}: line {line}: {msg}")]
    Results {
        /// The file.
        file: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// The solver could not be started.
    #[error("cannot run '{program}': {source}")]
    Solver {
        /// The program.
        program: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

impl FeError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}

/// `a × b`.
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// `a · b`.
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a − b`.
pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `a / |a|`, or `None` for a zero or non-finite vector.
pub(crate) fn unit(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(a, a).sqrt();
    (n > 0.0 && n.is_finite()).then(|| [a[0] / n, a[1] / n, a[2] / n])
}

/// The centroid of a cell's nodes (mm).
pub(crate) fn cell_centroid(mesh: &crate::mesh::Mesh, cell: &crate::mesh::Cell) -> [f64; 3] {
    let n = cell.nodes().len() as f64;
    let s = cell.nodes().iter().fold([0.0; 3], |s, &i| {
        let p = mesh.points[i as usize];
        [s[0] + p[0], s[1] + p[1], s[2] + p[2]]
    });
    [s[0] / n, s[1] / n, s[2] / n]
}
