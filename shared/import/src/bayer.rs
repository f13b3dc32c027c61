//! Demosaicing of RobotCar's single-channel Bayer GBRG images.
//!
//! The importer downsizes to 240 px anyway, so each 2×2 cell (G B / R G) becomes one RGB pixel
//! (R, mean of the two G, B): half resolution, no interpolation artefacts, and fast.

use quarry_store::RgbImage;

/// Converts a GBRG mosaic (`width` × `height` u8, both even) into a half-size RGB image.
pub fn gbrg_superpixel(raw: &[u8], width: u32, height: u32) -> Result<RgbImage, String> {
    let (w, h) = (width as usize, height as usize);
    if raw.len() != w * h {
        return Err(format!("Bayer buffer is {} bytes, {width}x{height} needs {}", raw.len(), w * h));
    }
    if w % 2 != 0 || h % 2 != 0 || w == 0 || h == 0 {
        return Err(format!("Bayer image {width}x{height} must have even, non-zero sides"));
    }
    let mut out = RgbImage::new(width / 2, height / 2);
    for y in 0..h / 2 {
        let top = &raw[2 * y * w..][..w];
        let bottom = &raw[(2 * y + 1) * w..][..w];
        let row = &mut out.pixels[y * (w / 2) * 3..][..(w / 2) * 3];
        for x in 0..w / 2 {
            let (g1, b) = (top[2 * x], top[2 * x + 1]);
            let (r, g2) = (bottom[2 * x], bottom[2 * x + 1]);
            row[3 * x] = r;
            row[3 * x + 1] = (g1 as u16 + g2 as u16).div_ceil(2) as u8;
            row[3 * x + 2] = b;
        }
    }
    Ok(out)
}

/// Mosaics an RGB image into GBRG (test fixtures write RobotCar-style images with it).
pub fn mosaic_gbrg(img: &RgbImage) -> Vec<u8> {
    let (w, h) = (img.width as usize, img.height as usize);
    let mut raw = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = &img.pixels[(y * w + x) * 3..][..3];
            raw[y * w + x] = match (y % 2, x % 2) {
                (0, 0) | (1, 1) => p[1],
                (0, 1) => p[2],
                _ => p[0],
            };
        }
    }
    raw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_colour_survives_mosaic_and_demosaic() {
        let mut img = RgbImage::new(8, 6);
        img.pixels.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&[200, 100, 30]));
        let out = gbrg_superpixel(&mosaic_gbrg(&img), 8, 6).unwrap();
        assert_eq!((out.width, out.height), (4, 3));
        assert!(out.pixels.chunks_exact(3).all(|p| p == [200, 100, 30]));
        assert!(gbrg_superpixel(&[0; 10], 5, 2).is_err());
    }
}
