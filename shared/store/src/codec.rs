//! Encoding and decoding of record payloads; decoded pixels are HWC RGB u8, row-major.

use std::io::Cursor;

use image::{ExtendedColorType, ImageEncoder, ImageFormat};

use crate::format::Codec;

/// A decoded image: `height` rows of `width` RGB pixels (HWC RGB u8).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    /// An all-black image.
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, pixels: vec![0; width as usize * height as usize * 3] }
    }
}

/// Why a payload could not be encoded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// The image library rejected the data.
    #[error("{codec} {op} failed: {source}")]
    Image {
        /// Codec in use.
        codec: &'static str,
        /// `encode` or `decode`.
        op: &'static str,
        /// Underlying error.
        source: image::ImageError,
    },
    /// zstd rejected the data.
    #[error("zstd {op} failed: {source}")]
    Zstd {
        /// `encode` or `decode`.
        op: &'static str,
        /// Underlying error.
        source: std::io::Error,
    },
    /// Decoded size differs from the size the index promises.
    #[error("decoded image is {got_w}x{got_h}, the index says {want_w}x{want_h}")]
    SizeMismatch {
        /// Width found.
        got_w: u32,
        /// Height found.
        got_h: u32,
        /// Width expected.
        want_w: u32,
        /// Height expected.
        want_h: u32,
    },
    /// A metadata-only entry has nothing to decode.
    #[error("the record has no pixels (metadata-only store)")]
    NoPixels,
    /// Pixel buffer length does not match width × height × 3.
    #[error("pixel buffer is {got} bytes, {width}x{height} RGB needs {want}")]
    BadBuffer {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
}

/// Encoder settings for new records.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncodeOptions {
    /// Codec of every record.
    pub codec: Codec,
    /// JPEG quality 1..=100 (ignored by other codecs).
    pub jpeg_quality: u8,
    /// zstd level (ignored by other codecs).
    pub zstd_level: i32,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        Self { codec: Codec::Jpeg, jpeg_quality: 90, zstd_level: 3 }
    }
}

/// Encodes an RGB image into a record payload.
pub fn encode(img: &RgbImage, opts: &EncodeOptions) -> Result<Vec<u8>, CodecError> {
    let want = img.width as usize * img.height as usize * 3;
    if img.pixels.len() != want {
        return Err(CodecError::BadBuffer { got: img.pixels.len(), want, width: img.width, height: img.height });
    }
    let mut out = Vec::with_capacity(want / 4);
    match opts.codec {
        Codec::None => return Err(CodecError::NoPixels),
        Codec::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, opts.jpeg_quality.clamp(1, 100))
            .write_image(&img.pixels, img.width, img.height, ExtendedColorType::Rgb8)
            .map_err(|source| CodecError::Image { codec: "jpeg", op: "encode", source })?,
        Codec::Png => image::codecs::png::PngEncoder::new(&mut out)
            .write_image(&img.pixels, img.width, img.height, ExtendedColorType::Rgb8)
            .map_err(|source| CodecError::Image { codec: "png", op: "encode", source })?,
        Codec::RawZstd => {
            out = zstd::bulk::compress(&img.pixels, opts.zstd_level)
                .map_err(|source| CodecError::Zstd { op: "encode", source })?
        }
    }
    Ok(out)
}

/// Decodes a payload of known size into a new image.
pub fn decode(codec: Codec, payload: &[u8], width: u32, height: u32) -> Result<RgbImage, CodecError> {
    let mut img = RgbImage::new(width, height);
    decode_into(codec, payload, &mut img)?;
    Ok(img)
}

/// Decodes a payload into `out`, whose size must be the size the index promises.
///
/// zstd output is capped at the expected size (a corrupt or hostile record cannot make it allocate more).
pub fn decode_into(codec: Codec, payload: &[u8], out: &mut RgbImage) -> Result<(), CodecError> {
    decode_to_slice(codec, payload, out.width, out.height, &mut out.pixels)
}

/// Decodes a payload of a `width`×`height` image straight into `out` (HWC RGB u8, exactly
/// `width × height × 3` bytes): a decoder writes pixels into shared memory with no extra copy.
pub fn decode_to_slice(
    codec: Codec,
    payload: &[u8],
    want_w: u32,
    want_h: u32,
    out: &mut [u8],
) -> Result<(), CodecError> {
    let want = want_w as usize * want_h as usize * 3;
    if out.len() != want {
        return Err(CodecError::BadBuffer { got: out.len(), want, width: want_w, height: want_h });
    }
    let format = match codec {
        Codec::None => return Err(CodecError::NoPixels),
        Codec::RawZstd => {
            let n = zstd::bulk::Decompressor::new()
                .and_then(|mut d| d.decompress_to_buffer(payload, &mut out[..]))
                .map_err(|source| CodecError::Zstd { op: "decode", source })?;
            if n != out.len() {
                return Err(CodecError::BadBuffer { got: n, want: out.len(), width: want_w, height: want_h });
            }
            return Ok(());
        }
        Codec::Jpeg => ImageFormat::Jpeg,
        Codec::Png => ImageFormat::Png,
    };
    let name = if format == ImageFormat::Jpeg { "jpeg" } else { "png" };
    let mut reader = image::ImageReader::with_format(Cursor::new(payload), format);
    reader.limits(image::Limits::default());
    let decoder = reader.into_decoder().map_err(|source| CodecError::Image { codec: name, op: "decode", source })?;
    let (w, h) = image::ImageDecoder::dimensions(&decoder);
    if (w, h) != (want_w, want_h) {
        return Err(CodecError::SizeMismatch { got_w: w, got_h: h, want_w, want_h });
    }
    if image::ImageDecoder::color_type(&decoder) == image::ColorType::Rgb8 {
        // Straight into the caller's buffer: no intermediate image.
        return image::ImageDecoder::read_image(decoder, out).map_err(|source| CodecError::Image {
            codec: name,
            op: "decode",
            source,
        });
    }
    let dynimg = image::DynamicImage::from_decoder(decoder).map_err(|source| CodecError::Image {
        codec: name,
        op: "decode",
        source,
    })?;
    out.copy_from_slice(dynimg.to_rgb8().as_raw());
    Ok(())
}

/// Resizes an RGB image with a bilinear filter (fast_image_resize, SIMD).
pub fn resize(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if img.width == width && img.height == height {
        return img.clone();
    }
    use fast_image_resize as fr;
    let src = fr::images::ImageRef::new(img.width, img.height, &img.pixels, fr::PixelType::U8x3)
        .expect("RgbImage invariant: pixels.len() == width*height*3");
    let mut dst = fr::images::Image::new(width, height, fr::PixelType::U8x3);
    let mut resizer = fr::Resizer::new();
    let opts = fr::ResizeOptions::new().resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
    resizer.resize(&src, &mut dst, Some(&opts)).expect("same pixel type on both sides");
    RgbImage { width, height, pixels: dst.into_vec() }
}

/// An image size given as `WxH` (a decoder's, a refresher's or `quarry eval`'s `--size`).
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').ok_or_else(|| format!("`{s}`: expected WxH, e.g. 240x180"))?;
    let n = |v: &str| {
        v.parse::<u32>().ok().filter(|&v| v > 0 && v <= 4096).ok_or_else(|| format!("`{s}`: use 1..=4096 pixels each"))
    };
    Ok((n(w)?, n(h)?))
}

/// Size that makes the longer side `longer` pixels, keeping the aspect ratio (as the paper: 1280×960 → 240×180).
pub fn fit_longer_side(width: u32, height: u32, longer: u32) -> (u32, u32) {
    if width >= height {
        (longer, ((height as u64 * longer as u64 + width as u64 / 2) / width as u64).max(1) as u32)
    } else {
        (((width as u64 * longer as u64 + height as u64 / 2) / height as u64).max(1) as u32, longer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for (i, px) in img.pixels.chunks_exact_mut(3).enumerate() {
            let (x, y) = (i as u32 % w, i as u32 / w);
            px.copy_from_slice(&[(x * 255 / w) as u8, (y * 255 / h) as u8, 128]);
        }
        img
    }

    #[test]
    fn lossless_codecs_round_trip_exactly() {
        let img = gradient(37, 21);
        for codec in [Codec::Png, Codec::RawZstd] {
            let opts = EncodeOptions { codec, ..Default::default() };
            let bytes = encode(&img, &opts).unwrap();
            assert_eq!(decode(codec, &bytes, 37, 21).unwrap(), img, "{codec:?}");
        }
    }

    #[test]
    fn jpeg_round_trip_is_close() {
        let img = gradient(64, 48);
        let bytes = encode(&img, &EncodeOptions::default()).unwrap();
        let back = decode(Codec::Jpeg, &bytes, 64, 48).unwrap();
        let err: f64 = img.pixels.iter().zip(&back.pixels).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>()
            / img.pixels.len() as f64;
        assert!(err < 4.0, "mean abs error {err}");
    }

    #[test]
    fn wrong_size_and_garbage_are_errors() {
        let img = gradient(16, 16);
        let bytes = encode(&img, &EncodeOptions { codec: Codec::Png, ..Default::default() }).unwrap();
        assert!(matches!(decode(Codec::Png, &bytes, 16, 15), Err(CodecError::SizeMismatch { .. })));
        assert!(decode(Codec::Jpeg, &[1, 2, 3, 4], 16, 16).is_err());
        assert!(decode(Codec::RawZstd, &bytes, 16, 16).is_err());
        let z = encode(&img, &EncodeOptions { codec: Codec::RawZstd, ..Default::default() }).unwrap();
        assert!(decode(Codec::RawZstd, &z, 16, 8).is_err(), "zstd output larger than promised must fail");
    }

    #[test]
    fn fit_longer_side_matches_the_paper() {
        assert_eq!(fit_longer_side(1280, 960, 240), (240, 180));
        assert_eq!(fit_longer_side(480, 640, 240), (180, 240));
    }

    #[test]
    fn sizes_parse_as_width_x_height_and_nonsense_is_refused() {
        assert_eq!(parse_size("120x90"), Ok((120, 90)));
        for bad in ["120", "0x90", "120x", "x90", "120x90x3", "-1x90", "5000x90"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn resize_keeps_flat_colour() {
        let mut img = RgbImage::new(80, 60);
        img.pixels.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&[10, 200, 30]));
        let small = resize(&img, 24, 18);
        assert!(small.pixels.chunks_exact(3).all(|p| p == [10, 200, 30]));
    }
}
