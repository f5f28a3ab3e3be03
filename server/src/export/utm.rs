//! WGS 84 → UTM (Universal Transverse Mercator), the forward projection only.
//!
//! The transverse Mercator projection by Krüger's series in n = f / (2 − f), to n⁴ (Karney 2011,
//! "Transverse Mercator with an accuracy of a few nanometers", eqs. 7–11 and 35; the series PROJ's
//! `etmerc`/`utm` uses, to fourth order here): sub-millimetre within a UTM zone.
//!
//! ```text
//! t  = sinh(atanh(sin φ) − e·atanh(e·sin φ)),   e = 2√n / (1 + n)
//! ξ' = atan(t / cos Δλ),  η' = atanh(sin Δλ / √(1 + t²))
//! E  = E₀ + k₀·A·(η' + Σⱼ αⱼ cos 2jξ' sinh 2jη'),  N = N₀ + k₀·A·(ξ' + Σⱼ αⱼ sin 2jξ' cosh 2jη')
//! A  = a / (1 + n) · (1 + n²/4 + n⁴/64),  k₀ = 0.9996,  E₀ = 500 km,  N₀ = 0 (north) or 10 000 km (south)
//! ```
//!
//! Zones are 6° wide from 180° W, with the Norway (32V) and Svalbard (31X–37X) exceptions;
//! latitudes 80° S to 84° N. EPSG codes: 326zz (north), 327zz (south).

/// WGS 84 semi-major axis, m.
const A_WGS84: f64 = 6_378_137.0;
/// WGS 84 flattening.
const F_WGS84: f64 = 1.0 / 298.257_223_563;
/// UTM central scale factor.
const K0: f64 = 0.9996;

/// A UTM zone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Zone {
    /// 1 … 60.
    pub number: u8,
    /// Northern hemisphere (N₀ = 0) or southern (N₀ = 10 000 km).
    pub north: bool,
}

impl Zone {
    /// The zone of a position (degrees), `None` outside 80° S … 84° N.
    pub fn of(lat: f64, lon: f64) -> Option<Zone> {
        if !(-80.0..=84.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            return None;
        }
        let mut number = (((lon + 180.0) / 6.0).floor() as i32 + 1).clamp(1, 60) as u8;
        if (56.0..64.0).contains(&lat) && (3.0..12.0).contains(&lon) {
            number = 32;
        }
        if (72.0..=84.0).contains(&lat) && (0.0..42.0).contains(&lon) {
            number = match lon {
                l if l < 9.0 => 31,
                l if l < 21.0 => 33,
                l if l < 33.0 => 35,
                _ => 37,
            };
        }
        Some(Zone { number, north: lat >= 0.0 })
    }

    /// The zone's EPSG code on WGS 84.
    pub fn epsg(&self) -> u16 {
        (if self.north { 32600 } else { 32700 }) + self.number as u16
    }

    /// The central meridian, degrees.
    pub fn central_meridian(&self) -> f64 {
        -183.0 + 6.0 * self.number as f64
    }

    /// E.g. `WGS 84 / UTM zone 32N` (the EPSG name).
    pub fn name(&self) -> String {
        format!("WGS 84 / UTM zone {}{}", self.number, if self.north { 'N' } else { 'S' })
    }

    /// (easting, northing) in metres of a position (degrees) in this zone.
    pub fn forward(&self, lat: f64, lon: f64) -> (f64, f64) {
        let n = F_WGS84 / (2.0 - F_WGS84);
        let (n2, n3, n4) = (n * n, n * n * n, n * n * n * n);
        let a_rect = A_WGS84 / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0);
        let alpha = [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0,
            49561.0 * n4 / 161280.0,
        ];
        let e = 2.0 * n.sqrt() / (1.0 + n);
        let phi = lat.to_radians();
        let dlambda = (lon - self.central_meridian()).to_radians();
        let t = (phi.sin().atanh() - e * (e * phi.sin()).atanh()).sinh();
        let xi = t.atan2(dlambda.cos());
        let eta = (dlambda.sin() / (1.0 + t * t).sqrt()).atanh();
        let (mut x, mut y) = (xi, eta);
        for (j, a) in alpha.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            x += a * (k * xi).sin() * (k * eta).cosh();
            y += a * (k * xi).cos() * (k * eta).sinh();
        }
        let easting = 500_000.0 + K0 * a_rect * y;
        let northing = (if self.north { 0.0 } else { 10_000_000.0 }) + K0 * a_rect * x;
        (easting, northing)
    }
}

/// A position `north`, `east` metres from `(lat0, lon0)` on the local tangent plane, to first
/// order (meridian and prime-vertical radii of curvature at `lat0`), as (lat, lon) degrees.
pub fn offset(lat0: f64, lon0: f64, north: f64, east: f64) -> (f64, f64) {
    let e2 = F_WGS84 * (2.0 - F_WGS84);
    let s = lat0.to_radians().sin();
    let w = (1.0 - e2 * s * s).sqrt();
    let m = A_WGS84 * (1.0 - e2) / (w * w * w);
    let nu = A_WGS84 / w;
    (lat0 + (north / m).to_degrees(), lon0 + (east / (nu * lat0.to_radians().cos())).to_degrees())
}

/// The UTM placement of a local NED frame at a geodetic origin: the origin's easting/northing
/// and the Jacobian ∂(E, N)/∂(east, north) there (meridian convergence and point scale), by
/// central differences of [`offset`] + [`Zone::forward`] over ±`H` metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    pub zone: Zone,
    pub easting: f64,
    pub northing: f64,
    /// `[[∂E/∂east, ∂E/∂north], [∂N/∂east, ∂N/∂north]]`.
    pub jacobian: [[f64; 2]; 2],
}

impl Placement {
    /// `None` outside the UTM latitudes.
    pub fn at(lat0: f64, lon0: f64) -> Option<Placement> {
        const H: f64 = 1.0;
        let zone = Zone::of(lat0, lon0)?;
        let at = |north: f64, east: f64| {
            let (la, lo) = offset(lat0, lon0, north, east);
            zone.forward(la, lo)
        };
        let (easting, northing) = zone.forward(lat0, lon0);
        let (pe, me, pn, mn) = (at(0.0, H), at(0.0, -H), at(H, 0.0), at(-H, 0.0));
        let jacobian = [
            [(pe.0 - me.0) / (2.0 * H), (pn.0 - mn.0) / (2.0 * H)],
            [(pe.1 - me.1) / (2.0 * H), (pn.1 - mn.1) / (2.0 * H)],
        ];
        Some(Placement { zone, easting, northing, jacobian })
    }

    /// (E, N) of a local point `east`, `north` metres from the origin, by the linearisation.
    pub fn linear(&self, east: f64, north: f64) -> (f64, f64) {
        let j = &self.jacobian;
        (self.easting + j[0][0] * east + j[0][1] * north, self.northing + j[1][0] * east + j[1][1] * north)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dms(d: f64, m: f64, s: f64) -> f64 {
        d.signum() * (d.abs() + m / 60.0 + s / 3600.0)
    }

    #[test]
    fn published_reference_points() {
        // The CN Tower, Toronto: 43°38′33.24″N 79°23′13.7″W → 17T 630084 E 4833438 N (the worked
        // example of the Wikipedia "Universal Transverse Mercator coordinate system" article, to 1 m).
        let (lat, lon) = (dms(43.0, 38.0, 33.24), -dms(79.0, 23.0, 13.7));
        let z = Zone::of(lat, lon).unwrap();
        assert_eq!((z.number, z.north, z.epsg()), (17, true, 32617));
        let (e, n) = z.forward(lat, lon);
        assert!((e - 630_084.0).abs() < 1.0 && (n - 4_833_438.0).abs() < 1.0, "{e} {n}");
        // The same point to 1 mm by PROJ 9.5.1 (pyproj 3.7.2, `Transformer.from_crs(4326, 32617)`):
        // 630 084.3105 E 4 833 438.5488 N.
        assert!((e - 630_084.3105).abs() < 1e-3 && (n - 4_833_438.5488).abs() < 1e-3, "{e} {n}");
        // PROJ 9.5.1: 50°N 7°E → 32U 356 670.8761 E 5 540 547.3699 N.
        let z = Zone::of(50.0, 7.0).unwrap();
        assert_eq!(z.epsg(), 32632);
        let (e, n) = z.forward(50.0, 7.0);
        assert!((e - 356_670.8761).abs() < 1e-3 && (n - 5_540_547.3699).abs() < 1e-3, "{e} {n}");
    }

    #[test]
    fn southern_hemisphere_and_central_meridian() {
        // On the central meridian E = 500 000 exactly; on the equator N = 0 (north) / 10⁷ (south).
        let z = Zone::of(-33.0, 151.2153).unwrap();
        assert_eq!((z.number, z.north, z.epsg()), (56, false, 32756));
        let (e, _) = z.forward(-33.0, z.central_meridian());
        assert!((e - 500_000.0).abs() < 1e-6);
        let (_, n) = Zone { number: 31, north: true }.forward(0.0, 3.0);
        assert!(n.abs() < 1e-6);
        // The meridian arc from the equator to 45° on WGS 84 is 4 984 944.378 m; × k₀ on the CM.
        let (_, n) = Zone { number: 31, north: true }.forward(45.0, 3.0);
        assert!((n - 0.9996 * 4_984_944.378).abs() < 1e-3, "{n}");
        // PROJ 9.5.1: 33.8568°S 151.2153°E → 56H 334 900.5697 E 6 252 288.7529 N.
        let (e, n) = z.forward(-33.8568, 151.2153);
        assert!((e - 334_900.5697).abs() < 1e-3 && (n - 6_252_288.7529).abs() < 1e-3, "{e} {n}");
    }

    #[test]
    fn zone_exceptions() {
        assert_eq!(Zone::of(60.0, 5.0).unwrap().number, 32); // Norway: 31V → 32V
        assert_eq!(Zone::of(78.0, 15.0).unwrap().number, 33); // Svalbard
        assert_eq!(Zone::of(78.0, 8.9).unwrap().number, 31);
        assert_eq!(Zone::of(0.0, -180.0).unwrap().number, 1);
        assert_eq!(Zone::of(0.0, 180.0).unwrap().number, 60);
        assert!(Zone::of(85.0, 0.0).is_none());
        assert!(Zone::of(-80.5, 0.0).is_none());
    }

    #[test]
    fn placement_matches_the_projection_and_has_the_convergence() {
        // 10 km from the origin the linearisation is within a few centimetres of the projection.
        let p = Placement::at(50.0, 8.5).unwrap();
        for (east, north) in [(1000.0, 0.0), (0.0, 1000.0), (-700.0, 700.0)] {
            let (la, lo) = offset(50.0, 8.5, north, east);
            let exact = p.zone.forward(la, lo);
            let lin = p.linear(east, north);
            assert!((exact.0 - lin.0).abs() < 0.2 && (exact.1 - lin.1).abs() < 0.2, "{exact:?} {lin:?}");
        }
        // PROJ 9.5.1: the origin 50°N 8.5°E → 32U 464 166.5408 E 5 538 750.4776 N.
        assert!((p.easting - 464_166.5408).abs() < 1e-3 && (p.northing - 5_538_750.4776).abs() < 1e-3, "{p:?}");
        // Convergence γ (true north → grid north, clockwise) = atan2(−∂E/∂north, ∂N/∂north)
        // ≈ Δλ·sin φ: negative west of the central meridian (9° E).
        let j = p.jacobian;
        let gamma = (-j[0][1]).atan2(j[1][1]).to_degrees();
        let approx = (8.5f64 - 9.0) * 50f64.to_radians().sin();
        assert!((gamma - approx).abs() < 1e-3, "{gamma} {approx}");
        // Point scale k ≈ k₀·(1 + (Δλ cos φ)² / 2) (0.5° from the CM at 50°: 0.999616).
        let k = (j[0][0] * j[0][0] + j[1][0] * j[1][0]).sqrt();
        let k_approx = 0.9996 * (1.0 + ((0.5f64).to_radians() * 50f64.to_radians().cos()).powi(2) / 2.0);
        assert!((k - k_approx).abs() < 1e-7, "{k} {k_approx}");
    }
}
