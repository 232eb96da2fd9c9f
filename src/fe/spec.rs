//! What an FE model holds besides the mesh: material, activations, passive regions, loads, fixed node
//! sets and the anatomical axes — parsed once from the command line or a request.

use serde::{Deserialize, Serialize};

use super::{cell_centroid, cross, dot, unit, FeError};
use crate::mesh::Mesh;

/// The passive tissue: a 5-parameter Mooney–Rivlin (polynomial N = 2) material, SI units. Fields left
/// out of a JSON object take the paper's values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MooneyRivlin {
    /// C10 (Pa); paper 1037 Pa.
    pub c10_pa: f64,
    /// C01 (Pa); paper 0.
    pub c01_pa: f64,
    /// C20 (Pa); paper 486 Pa.
    pub c20_pa: f64,
    /// C11 (Pa); paper 0.
    pub c11_pa: f64,
    /// C02 (Pa); paper 0.
    pub c02_pa: f64,
    /// Bulk modulus K (Pa), `D1 = 2/K`; 2·10⁷ Pa (the paper's "2.107 Pa" read as 2·10⁷).
    pub bulk_modulus_pa: f64,
    /// Mass density (kg/m³) for gravity; 1050 kg/m³ (soft tissue, about water's).
    pub density_kg_m3: f64,
}

impl Default for MooneyRivlin {
    fn default() -> Self {
        Self {
            c10_pa: 1037.0,
            c01_pa: 0.0,
            c20_pa: 486.0,
            c11_pa: 0.0,
            c02_pa: 0.0,
            bulk_modulus_pa: 2.0e7,
            density_kg_m3: 1050.0,
        }
    }
}

impl MooneyRivlin {
    /// Check the values: finite, C10 + C01 > 0 (a positive shear modulus), bulk modulus and density
    /// positive, the bulk modulus at least the shear modulus (a tissue, not a foam).
    pub fn validate(&self) -> Result<(), FeError> {
        let all = [
            self.c10_pa,
            self.c01_pa,
            self.c20_pa,
            self.c11_pa,
            self.c02_pa,
            self.bulk_modulus_pa,
            self.density_kg_m3,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(FeError::BadValue("material values must be finite numbers".into()));
        }
        let mu = self.shear_modulus_pa();
        if mu <= 0.0 {
            return Err(FeError::BadValue(format!(
                "c10_pa + c01_pa must be positive (shear modulus {mu} Pa)"
            )));
        }
        if self.bulk_modulus_pa < mu || self.density_kg_m3 <= 0.0 {
            return Err(FeError::BadValue(format!(
                "bulk_modulus_pa ({}) must be at least the shear modulus ({mu} Pa) and density_kg_m3 ({}) positive",
                self.bulk_modulus_pa, self.density_kg_m3
            )));
        }
        Ok(())
    }

    /// Small-strain shear modulus `μ = 2 (C10 + C01)` (Pa).
    pub fn shear_modulus_pa(&self) -> f64 {
        2.0 * (self.c10_pa + self.c01_pa)
    }

    /// Small-strain Young's modulus `E = 9Kμ / (3K + μ)` (Pa).
    pub fn youngs_modulus_pa(&self) -> f64 {
        let (k, mu) = (self.bulk_modulus_pa, self.shear_modulus_pa());
        9.0 * k * mu / (3.0 * k + mu)
    }
}

/// Anatomical directions of the mesh frame (unit vectors, mesh coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Axes {
    /// Towards the front (the tongue tip). The atlas of `assets/tongue`: `(-1, 0, 0)` (+x posterior).
    pub anterior: [f64; 3],
    /// Upwards. The atlas: `(0, 0, 1)`.
    pub superior: [f64; 3],
}

impl Default for Axes {
    fn default() -> Self {
        Self { anterior: [-1.0, 0.0, 0.0], superior: [0.0, 0.0, 1.0] }
    }
}

impl Axes {
    /// The subject's right, `anterior × superior` (the atlas: `(0, 1, 0)`, where the `_R` muscles lie).
    pub fn right(&self) -> [f64; 3] {
        cross(self.anterior, self.superior)
    }

    /// Axes from two vectors, checked to be non-zero and perpendicular (within 1°) and normalised.
    pub fn new(anterior: [f64; 3], superior: [f64; 3]) -> Result<Self, FeError> {
        let bad = || {
            FeError::BadValue(format!("axes {anterior:?} / {superior:?} must be non-zero and perpendicular"))
        };
        let (a, s) = (unit(anterior).ok_or_else(bad)?, unit(superior).ok_or_else(bad)?);
        if dot(a, s).abs() > 1f64.to_radians().sin() {
            return Err(bad());
        }
        Ok(Self { anterior: a, superior: s })
    }
}

/// A side of the mid-sagittal plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The subject's left.
    Left,
    /// The subject's right.
    Right,
}

/// A muscle, or one side of it: `NAME` or `NAME:left|right`. `NAME` is an element set of the mesh
/// (case-insensitive) or a bilateral group: `GGP` is `GGP_L` ∪ `GGP_R`. A side of a bilateral group is
/// its `_L` or `_R` set (`GGP:right` = `GGP_R`); a side of any other set keeps the elements whose
/// centroid lies on that side of the mesh's mid-sagittal plane (the mid-plane of its bounding box along
/// [`Axes::right`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MuscleSelector {
    /// Element set or group name.
    pub name: String,
    /// Only this side, if given.
    pub side: Option<Side>,
}

impl MuscleSelector {
    /// Parse `NAME[:left|right]`.
    pub fn parse(s: &str) -> Result<Self, FeError> {
        let (name, side) = match s.split_once(':') {
            None => (s, None),
            Some((n, "left")) => (n, Some(Side::Left)),
            Some((n, "right")) => (n, Some(Side::Right)),
            Some((_, r)) => {
                return Err(FeError::BadValue(format!("region '{r}' in '{s}' is not 'left' or 'right'")))
            }
        };
        if name.is_empty() {
            return Err(FeError::BadValue(format!("'{s}' names no muscle")));
        }
        Ok(Self { name: name.to_string(), side })
    }

    /// The element sets the name stands for: the set of that name, else the `_L` and `_R` sets.
    pub fn set_names(&self, mesh: &Mesh) -> Result<Vec<String>, FeError> {
        self.set_names_among(&mesh.element_sets.keys().cloned().collect::<Vec<_>>())
    }

    /// [`Self::set_names`] among the element set names `known` (e.g. an atlas record's).
    pub fn set_names_among(&self, known: &[String]) -> Result<Vec<String>, FeError> {
        let matching = |n: &str| -> Vec<String> {
            known.iter().filter(|k| k.eq_ignore_ascii_case(n)).cloned().collect()
        };
        let mut sets = matching(&self.name);
        if sets.is_empty() {
            sets = matching(&format!("{}_L", self.name));
            sets.extend(matching(&format!("{}_R", self.name)));
        }
        if sets.is_empty() {
            return Err(FeError::UnknownMuscle { name: self.name.clone(), known: known.join(", ") });
        }
        Ok(sets)
    }

    /// The selected cells (0-based, ascending).
    pub fn cells(&self, mesh: &Mesh, axes: &Axes) -> Result<Vec<u32>, FeError> {
        let mut sets = self.set_names(mesh)?;
        // A bilateral group's side is its `_L` / `_R` set, the atlas' own labels.
        let suffix = match self.side {
            Some(Side::Left) => "_L",
            Some(Side::Right) => "_R",
            None => "",
        };
        let sided: Vec<String> = sets
            .iter()
            .filter(|n| !suffix.is_empty() && n.to_ascii_uppercase().ends_with(suffix))
            .cloned()
            .collect();
        let by_label = sets.len() > 1 && !sided.is_empty();
        if by_label {
            sets = sided;
        }
        let mut cells: Vec<u32> = sets.iter().flat_map(|s| mesh.element_sets[s].iter().copied()).collect();
        cells.sort_unstable();
        cells.dedup();
        if let Some(side) = self.side.filter(|_| !by_label) {
            let right = axes.right();
            let (lo, hi) = mesh.points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                let v = dot(*p, right);
                (lo.min(v), hi.max(v))
            });
            let mid = 0.5 * (lo + hi);
            cells.retain(|&c| {
                let v = dot(cell_centroid(mesh, &mesh.cells[c as usize]), right) - mid;
                (side == Side::Right) == (v > 0.0)
            });
        }
        Ok(cells)
    }
}

/// One activated muscle: `MUSCLE=LEVEL`, LEVEL the active contraction `e` along the fibres
/// (0.1 = the fibres' stress-free length shortened by 10 %), in (0, 0.5].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Activation {
    /// The muscle.
    pub muscle: MuscleSelector,
    /// Contraction along the fibres (dimensionless).
    pub level: f64,
}

impl Activation {
    /// Parse `MUSCLE[:side]=LEVEL`.
    pub fn parse(s: &str) -> Result<Self, FeError> {
        let (m, l) =
            s.split_once('=').ok_or_else(|| FeError::BadValue(format!("'{s}' is not MUSCLE=LEVEL")))?;
        let level: f64 =
            l.trim().parse().map_err(|_| FeError::BadValue(format!("level '{l}' is not a number")))?;
        if !(level > 0.0 && level <= 0.5) {
            return Err(FeError::BadValue(format!(
                "level {level} of '{m}' must be a contraction in (0, 0.5] (0.1 = 10 %)"
            )));
        }
        Ok(Self { muscle: MuscleSelector::parse(m.trim())?, level })
    }
}

/// A node set whose displacements are fixed to 0, per component (x, y, z).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FixedSet {
    /// Node set name.
    pub set: String,
    /// Which displacement components are fixed.
    pub dofs: [bool; 3],
}

impl FixedSet {
    /// All three components of `set` fixed.
    pub fn all(set: &str) -> Self {
        Self { set: set.to_string(), dofs: [true; 3] }
    }
}

/// The CalculiX element written for hexahedra.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum HexElement {
    /// `C3D8`, fully integrated: converges on the atlas at the paper's bulk modulus, but locks
    /// volumetrically (a 50 mm column under gravity sags 0.17 mm instead of the analytic 2.07 mm).
    #[default]
    C3d8,
    /// `C3D8I`, incompatible modes: no such locking (the column sags 1.82 mm), but at the paper's
    /// bulk modulus it does not converge on the atlas' GGp activation.
    C3d8i,
}

impl HexElement {
    /// The CalculiX type name.
    pub fn calculix_type(self) -> &'static str {
        match self {
            HexElement::C3d8 => "C3D8",
            HexElement::C3d8i => "C3D8I",
        }
    }
}

/// The interpolation order of the CalculiX deck's elements.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ElementOrder {
    /// Quadratic elements with straight-edged midside nodes ([`crate::mesh::quadratic`]): `C3D10`,
    /// `C3D15`, `C3D20R`, pyramids as collapsed `C3D20R` — no volumetric locking at the paper's bulk
    /// modulus (the 50 mm column sags within a few per cent of the analytic estimate).
    #[default]
    Quadratic,
    /// The mesh's own linear elements: `C3D4`, `C3D6`, hexahedra as [`HexElement`], pyramids as
    /// collapsed `C3D8`; an order of magnitude faster to solve, but the default `C3D8` locks.
    Linear,
}

/// Everything of an FE model but the mesh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeSpec {
    /// Passive material (every element).
    pub material: MooneyRivlin,
    /// Activated muscles.
    pub activations: Vec<Activation>,
    /// Regions kept passive whatever is activated (e.g. excised and reconstructed tissue).
    pub passive: Vec<MuscleSelector>,
    /// Apply gravity (along `−superior`, 9.81 m/s²).
    pub gravity: bool,
    /// Fixed node sets; default the mandible contact and the base ([`super::boundary`]).
    pub fixed: Vec<FixedSet>,
    /// Anatomical axes of the mesh frame.
    pub axes: Axes,
    /// The element order of the CalculiX deck.
    #[serde(default)]
    pub element_order: ElementOrder,
    /// The element for hexahedra in a linear deck (tetrahedra, wedges and pyramids are C3D4, C3D6,
    /// C3D8 there).
    #[serde(default)]
    pub hex_element: HexElement,
}

impl FeSpec {
    /// The number of nodes with at least one fixed component; an error when a fixed set is not in the
    /// mesh or nothing is fixed (the static problem would be singular).
    pub fn fixed_node_count(&self, mesh: &Mesh) -> Result<usize, FeError> {
        let mut fixed = vec![false; mesh.points.len()];
        for f in &self.fixed {
            let ids = mesh.node_sets.get(&f.set).ok_or_else(|| FeError::UnknownNodeSet(f.set.clone()))?;
            if f.dofs.iter().any(|&d| d) {
                ids.iter().for_each(|&n| fixed[n as usize] = true);
            }
        }
        match fixed.iter().filter(|&&f| f).count() {
            0 => Err(FeError::NothingFixed(self.fixed.iter().map(|f| f.set.clone()).collect())),
            n => Ok(n),
        }
    }
}

impl Default for FeSpec {
    fn default() -> Self {
        Self {
            material: MooneyRivlin::default(),
            activations: Vec::new(),
            passive: Vec::new(),
            gravity: false,
            fixed: vec![FixedSet::all(super::boundary::MANDIBLE), FixedSet::all(super::boundary::BASE)],
            axes: Axes::default(),
            element_order: ElementOrder::default(),
            hex_element: HexElement::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_selectors_and_levels() {
        assert_eq!(
            MuscleSelector::parse("GGP:right").unwrap(),
            MuscleSelector { name: "GGP".into(), side: Some(Side::Right) }
        );
        assert!(MuscleSelector::parse("GGP:up").is_err());
        assert!(MuscleSelector::parse(":left").is_err());
        let a = Activation::parse("GGP_L=0.15").unwrap();
        assert_eq!((a.muscle.name.as_str(), a.level), ("GGP_L", 0.15));
        for bad in ["GGP", "GGP=x", "GGP=0", "GGP=0.7", "GGP=NaN"] {
            assert!(Activation::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(Axes::default().right(), [0.0, 1.0, 0.0]);
        assert!(Axes::new([1.0, 0.0, 0.0], [1.0, 0.1, 0.0]).is_err());
        let m = MooneyRivlin::default();
        assert!(m.validate().is_ok());
        assert_eq!(m.shear_modulus_pa(), 2074.0);
        let partial: MooneyRivlin = serde_json::from_str(r#"{"c10_pa": 2000}"#).unwrap();
        assert_eq!((partial.c10_pa, partial.c20_pa), (2000.0, 486.0));
        assert!(serde_json::from_str::<MooneyRivlin>(r#"{"c1": 2}"#).is_err());
        for bad in [
            MooneyRivlin { c10_pa: -1037.0, ..m },
            MooneyRivlin { bulk_modulus_pa: 100.0, ..m },
            MooneyRivlin { density_kg_m3: 0.0, ..m },
            MooneyRivlin { c20_pa: f64::NAN, ..m },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        // 9Kμ/(3K+μ) = 6221.78 Pa, just under the incompressible 3μ = 6222 Pa.
        assert!((m.youngs_modulus_pa() - 6221.78).abs() < 0.01, "{}", m.youngs_modulus_pa());
    }
}
