//! The GeoTIFF export: one image of `width × height` pixels, three float32 samples per pixel
//! (pixel-interleaved bands 1 elevation, 2 uncertainty, 3 count), Deflate-compressed, written by
//! the `tiff` crate's encoder with the GeoTIFF 1.1 tags added to its directory:
//!
//! | tag | what |
//! | --- | --- |
//! | 33550 ModelPixelScale, 33922 ModelTiepoint | local CRS: the north-west corner and the cell size (north-up) |
//! | 34264 ModelTransformation | UTM: the affine of [`MapGrid::geotransform`] (convergence, scale) |
//! | 34735 GeoKeyDirectory, 34737 GeoAsciiParams | the CRS (below), PixelIsArea |
//! | 42112 GDAL_METADATA | band descriptions `elevation`, `uncertainty`, `count` and units |
//! | 42113 GDAL_NODATA | `-99999` |
//!
//! CRS keys: UTM — GTModelType 1 (projected), ProjectedCSType EPSG 326zz / 327zz; local —
//! GTModelType 32767 (user-defined: an engineering CRS, which GDAL reads as `LOCAL_CS`) with
//! ProjLinearUnits 9001 (metre) and a citation naming the origin.

use std::io::Cursor;

use tiff::encoder::colortype::ColorType;
use tiff::encoder::{TiffEncoder, compression::Deflate};
use tiff::tags::{PhotometricInterpretation, SampleFormat, Tag};

use super::{Georef, MapGrid, NODATA};

/// Three float32 samples per pixel, no colour meaning (BlackIsZero plus two unspecified extra
/// samples, as GDAL writes multi-band float rasters).
struct ThreeBandF32;

impl ColorType for ThreeBandF32 {
    type Inner = f32;
    const TIFF_VALUE: PhotometricInterpretation = PhotometricInterpretation::BlackIsZero;
    const BITS_PER_SAMPLE: &'static [u16] = &[32, 32, 32];
    const SAMPLE_FORMAT: &'static [SampleFormat] = &[SampleFormat::IEEEFP, SampleFormat::IEEEFP, SampleFormat::IEEEFP];
}

const EXTRA_SAMPLES: u16 = 338;
const MODEL_PIXEL_SCALE: u16 = 33550;
const MODEL_TIEPOINT: u16 = 33922;
const MODEL_TRANSFORMATION: u16 = 34264;
const GEO_KEY_DIRECTORY: u16 = 34735;
const GEO_ASCII_PARAMS: u16 = 34737;
const GDAL_METADATA: u16 = 42112;
const GDAL_NODATA: u16 = 42113;

// GeoKey ids and values (GeoTIFF 1.1, OGC 19-008r4).
const GT_MODEL_TYPE: u16 = 1024;
const GT_RASTER_TYPE: u16 = 1025;
const GT_CITATION: u16 = 1026;
const PROJECTED_CS_TYPE: u16 = 3072;
const PROJ_LINEAR_UNITS: u16 = 3076;
const MODEL_TYPE_PROJECTED: u16 = 1;
const USER_DEFINED: u16 = 32767;
const RASTER_PIXEL_IS_AREA: u16 = 1;
const LINEAR_METER: u16 = 9001;

/// The GeoKeyDirectory (header + sorted keys) and the GeoAsciiParams it points into.
fn geo_keys(m: &MapGrid) -> (Vec<u16>, String) {
    let citation = format!("{}|", m.crs_name());
    let mut keys: Vec<[u16; 4]> = vec![[GT_RASTER_TYPE, 0, 1, RASTER_PIXEL_IS_AREA], [GT_CITATION, GEO_ASCII_PARAMS, citation.len() as u16, 0]];
    match m.georef {
        Georef::Local => {
            keys.push([GT_MODEL_TYPE, 0, 1, USER_DEFINED]);
            keys.push([PROJ_LINEAR_UNITS, 0, 1, LINEAR_METER]);
        }
        Georef::Utm { placement, .. } => {
            keys.push([GT_MODEL_TYPE, 0, 1, MODEL_TYPE_PROJECTED]);
            keys.push([PROJECTED_CS_TYPE, 0, 1, placement.zone.epsg()]);
            keys.push([PROJ_LINEAR_UNITS, 0, 1, LINEAR_METER]);
        }
    }
    keys.sort_by_key(|k| k[0]);
    let mut dir = vec![1, 1, 1, keys.len() as u16];
    dir.extend(keys.iter().flatten());
    (dir, citation)
}

/// GDAL's per-band metadata: descriptions and units.
fn gdal_metadata() -> String {
    let mut s = String::from("<GDALMetadata>\n");
    for (band, (name, unit)) in [("elevation", "metre"), ("uncertainty", "metre"), ("count", "")].iter().enumerate() {
        s.push_str(&format!("  <Item name=\"DESCRIPTION\" sample=\"{band}\" role=\"description\">{name}</Item>\n"));
        if !unit.is_empty() {
            s.push_str(&format!("  <Item name=\"UNITTYPE\" sample=\"{band}\" role=\"unittype\">{unit}</Item>\n"));
        }
    }
    s.push_str("  <Item name=\"ELEVATION_CONVENTION\">positive up, metres from the NED origin (= -seabed_z)</Item>\n</GDALMetadata>");
    s
}

/// The pixels, band-interleaved by pixel, nodata in empty cells.
fn pixels(m: &MapGrid) -> Vec<f32> {
    let f = |v: f64| if v.is_finite() { v as f32 } else { NODATA as f32 };
    let mut data = Vec::with_capacity(3 * m.width * m.height);
    for k in 0..m.width * m.height {
        data.extend_from_slice(&[f(m.elevation[k]), f(m.uncertainty[k]), f(m.count[k])]);
    }
    data
}

/// The GeoTIFF's bytes.
pub fn write(m: &MapGrid) -> Result<Vec<u8>, tiff::TiffError> {
    let mut out = Cursor::new(Vec::new());
    {
        let mut enc = TiffEncoder::new(&mut out)?;
        let mut image = enc.new_image_with_compression::<ThreeBandF32, _>(m.width as u32, m.height as u32, Deflate::default())?;
        let dir = image.encoder();
        dir.write_tag(Tag::from_u16_exhaustive(EXTRA_SAMPLES), &[0u16, 0][..])?;
        match m.georef {
            Georef::Local => {
                let (west, north) = m.local(0.0, 0.0);
                dir.write_tag(Tag::from_u16_exhaustive(MODEL_PIXEL_SCALE), &[m.cell, m.cell, 0.0][..])?;
                dir.write_tag(Tag::from_u16_exhaustive(MODEL_TIEPOINT), &[0.0, 0.0, 0.0, west, north, 0.0][..])?;
            }
            Georef::Utm { .. } => {
                let g = m.geotransform();
                let t = [g[1], g[2], 0.0, g[0], g[4], g[5], 0.0, g[3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
                dir.write_tag(Tag::from_u16_exhaustive(MODEL_TRANSFORMATION), &t[..])?;
            }
        }
        let (keys, ascii) = geo_keys(m);
        dir.write_tag(Tag::from_u16_exhaustive(GEO_KEY_DIRECTORY), &keys[..])?;
        dir.write_tag(Tag::from_u16_exhaustive(GEO_ASCII_PARAMS), ascii.as_str())?;
        dir.write_tag(Tag::from_u16_exhaustive(GDAL_METADATA), gdal_metadata().as_str())?;
        dir.write_tag(Tag::from_u16_exhaustive(GDAL_NODATA), format!("{NODATA}").as_str())?;
        image.write_data(&pixels(m))?;
    }
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::super::tests::sample;
    use super::*;
    use serde_json::{Value, json};
    use tiff::decoder::Decoder;

    fn decode(bytes: &[u8]) -> Decoder<Cursor<&[u8]>> {
        Decoder::new(Cursor::new(bytes)).unwrap()
    }

    /// The pixels, read by hand (the `tiff` decoder has no 3-sample BlackIsZero colour type):
    /// every strip inflated (TIFF Deflate = a zlib stream), little-endian float32.
    fn pixels_of(bytes: &[u8], d: &mut Decoder<Cursor<&[u8]>>) -> Vec<f32> {
        use std::io::Read;
        assert_eq!(&bytes[..2], b"II", "little-endian TIFF");
        assert_eq!(d.get_tag_u32_vec(Tag::Compression).unwrap(), vec![8], "Deflate");
        assert_eq!(d.get_tag_u32_vec(Tag::SamplesPerPixel).unwrap(), vec![3]);
        assert_eq!(d.get_tag_u32_vec(Tag::from_u16_exhaustive(EXTRA_SAMPLES)).unwrap(), vec![0, 0]);
        let offsets = d.get_tag_u64_vec(Tag::StripOffsets).unwrap();
        let counts = d.get_tag_u64_vec(Tag::StripByteCounts).unwrap();
        let mut raw = Vec::new();
        for (o, c) in offsets.iter().zip(&counts) {
            flate2::read::ZlibDecoder::new(&bytes[*o as usize..(*o + *c) as usize]).read_to_end(&mut raw).unwrap();
        }
        raw.chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    }

    #[test]
    fn round_trip_pixels_and_georeferencing_tags() {
        let m = MapGrid::from_json(&sample(Value::Null)).unwrap();
        let bytes = write(&m).unwrap();
        let mut d = decode(&bytes);
        assert_eq!(d.dimensions().unwrap(), (2, 3));
        let px = pixels_of(&bytes, &mut d);
        assert_eq!(px.len(), 18);
        // pixel (row 0, col 0) = cell (i 2, j 0): elevation −12, σ 0.3, count 3
        assert_eq!(&px[0..3], &[-12.0, 0.3, 3.0]);
        // (row 0, col 1) is empty: nodata in every band
        assert_eq!(&px[3..6], &[-99999.0; 3]);
        let scale = d.get_tag_f64_vec(Tag::from_u16_exhaustive(MODEL_PIXEL_SCALE)).unwrap();
        assert_eq!(scale, vec![2.0, 2.0, 0.0]);
        let tie = d.get_tag_f64_vec(Tag::from_u16_exhaustive(MODEL_TIEPOINT)).unwrap();
        assert_eq!(tie, vec![0.0, 0.0, 0.0, -20.0, 106.0, 0.0]);
        let keys = d.get_tag_u16_vec(Tag::from_u16_exhaustive(GEO_KEY_DIRECTORY)).unwrap();
        assert_eq!(&keys[..4], &[1, 1, 1, 4]);
        assert!(keys.chunks(4).skip(1).any(|k| k == [GT_MODEL_TYPE, 0, 1, USER_DEFINED]));
        assert_eq!(d.get_tag_ascii_string(Tag::from_u16_exhaustive(GDAL_NODATA)).unwrap(), "-99999");
    }

    #[test]
    fn utm_grids_carry_the_epsg_and_the_affine() {
        let m = MapGrid::from_json(&sample(json!({"latitude": -33.8568, "longitude": 151.2153}))).unwrap();
        let bytes = write(&m).unwrap();
        let mut d = decode(&bytes);
        let keys = d.get_tag_u16_vec(Tag::from_u16_exhaustive(GEO_KEY_DIRECTORY)).unwrap();
        assert!(keys.chunks(4).skip(1).any(|k| k == [PROJECTED_CS_TYPE, 0, 1, 32756]));
        let ids: Vec<u16> = keys.chunks(4).skip(1).map(|k| k[0]).collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "keys sorted: {ids:?}");
        let t = d.get_tag_f64_vec(Tag::from_u16_exhaustive(MODEL_TRANSFORMATION)).unwrap();
        let g = m.geotransform();
        assert_eq!((t[3], t[7], t[0], t[5]), (g[0], g[3], g[1], g[5]));
        assert!(d.get_tag_f64_vec(Tag::from_u16_exhaustive(MODEL_TIEPOINT)).is_err());
    }
}
