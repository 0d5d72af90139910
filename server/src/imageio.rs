//! The server's one image decoder. Every path that turns uploaded or stored bytes into pixels
//! (`POST /segment`, `POST /interactions`, label overlays, the training scheduler) goes
//! through [`decode`]: the header is read first and its declared size checked against
//! [`PixelLimits`] before any pixel buffer exists, and the decoder itself runs under
//! `image::Limits` of exactly that size, so a small file declaring a huge image (a
//! decompression bomb) is refused without allocating it.

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};

/// Sizes an image may declare.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelLimits {
    /// Largest width × height.
    pub max_pixels: u64,
    /// Smallest width and smallest height (1: any).
    pub min_side: u32,
}

impl PixelLimits {
    /// At most `max_pixels`, any side of at least one pixel.
    pub fn at_most(max_pixels: u64) -> PixelLimits {
        PixelLimits {
            max_pixels,
            min_side: 1,
        }
    }
}

/// Why bytes did not become an image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Not an image of the format, truncated, or refused by the decoder's allocation limit.
    #[error("not a decodable image: {0}")]
    Undecodable(String),
    /// A side under [`PixelLimits::min_side`].
    #[error("{width}x{height} is under the minimum of {min}x{min} pixels")]
    TooSmall {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The minimum side.
        min: u32,
    },
    /// More pixels than [`PixelLimits::max_pixels`].
    #[error("{width}x{height} exceeds the limit of {limit} pixels")]
    TooLarge {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The limit.
        limit: u64,
    },
}

fn undecodable(e: impl std::fmt::Display) -> DecodeError {
    DecodeError::Undecodable(e.to_string())
}

/// The format of `bytes` from its signature, when it is one the server reads (PNG, JPEG).
pub fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    match image::guess_format(bytes) {
        Ok(f @ (ImageFormat::Png | ImageFormat::Jpeg)) => Some(f),
        _ => None,
    }
}

/// The size the header of `bytes` declares, checked against `limits`; no pixel is decoded.
pub fn dimensions(
    bytes: &[u8],
    format: ImageFormat,
    limits: &PixelLimits,
) -> Result<(u32, u32), DecodeError> {
    let (width, height) = ImageReader::with_format(Cursor::new(bytes), format)
        .into_dimensions()
        .map_err(undecodable)?;
    if width < limits.min_side || height < limits.min_side {
        return Err(DecodeError::TooSmall {
            width,
            height,
            min: limits.min_side,
        });
    }
    if u64::from(width) * u64::from(height) > limits.max_pixels {
        return Err(DecodeError::TooLarge {
            width,
            height,
            limit: limits.max_pixels,
        });
    }
    Ok((width, height))
}

/// Decodes `bytes` as `format` into RGB after [`dimensions`] accepted its declared size.
pub fn decode(
    bytes: &[u8],
    format: ImageFormat,
    limits: &PixelLimits,
) -> Result<RgbImage, DecodeError> {
    let (width, height) = dimensions(bytes, format, limits)?;
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut lim = image::Limits::default();
    lim.max_image_width = Some(width);
    lim.max_image_height = Some(height);
    // RGBA16 of the declared size is the largest buffer a decoder may legitimately need.
    lim.max_alloc = Some(u64::from(width) * u64::from(height) * 8 + (1 << 20));
    reader.limits(lim);
    Ok(reader.decode().map_err(undecodable)?.into_rgb8())
}

/// [`decode`] with the format taken from the signature (stored blobs, whose type was checked
/// when they were uploaded).
pub fn decode_sniffed(bytes: &[u8], limits: &PixelLimits) -> Result<RgbImage, DecodeError> {
    let format =
        sniff(bytes).ok_or_else(|| undecodable("not a PNG or JPEG (unrecognised signature)"))?;
    decode(bytes, format, limits)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::png_declaring;

    fn png(w: u32, h: u32) -> Vec<u8> {
        commonfate_proto::png::encode_png(&RgbImage::from_pixel(w, h, image::Rgb([9, 8, 7])))
    }

    #[test]
    fn a_bomb_is_refused_from_its_header() {
        let bomb = png_declaring(100_000, 100_000);
        assert!(bomb.len() < 100, "{} bytes", bomb.len());
        let limits = PixelLimits::at_most(4096 * 4096);
        assert_eq!(
            dimensions(&bomb, ImageFormat::Png, &limits),
            Err(DecodeError::TooLarge {
                width: 100_000,
                height: 100_000,
                limit: 4096 * 4096
            })
        );
        assert!(matches!(
            decode(&bomb, ImageFormat::Png, &limits),
            Err(DecodeError::TooLarge { .. })
        ));
        // Within the limit its missing pixel data is an error, not a panic.
        let short = png_declaring(64, 64);
        assert!(matches!(
            decode(&short, ImageFormat::Png, &limits),
            Err(DecodeError::Undecodable(_))
        ));
    }

    #[test]
    fn limits_bound_both_sides() {
        let limits = PixelLimits {
            max_pixels: 40 * 40,
            min_side: 32,
        };
        assert_eq!(
            decode(&png(40, 40), ImageFormat::Png, &limits).map(|i| i.dimensions()),
            Ok((40, 40))
        );
        assert!(matches!(
            decode(&png(31, 40), ImageFormat::Png, &limits),
            Err(DecodeError::TooSmall { min: 32, .. })
        ));
        assert!(matches!(
            decode(&png(41, 40), ImageFormat::Png, &limits),
            Err(DecodeError::TooLarge { .. })
        ));
        assert_eq!(
            decode_sniffed(&png(33, 35), &limits).map(|i| i.dimensions()),
            Ok((33, 35))
        );
        assert!(matches!(
            decode_sniffed(b"GIF89a....", &limits),
            Err(DecodeError::Undecodable(_))
        ));
    }
}
