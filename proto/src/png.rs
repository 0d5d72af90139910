//! PNG encoding of camera frames with the settings every commonfate producer uses (the
//! worker's uploads, the simulator's datasets and passive pairs). Behind the `png` feature,
//! so crates that only need the wire types do not build an image codec.

/// `img` as PNG with fast deflate and adaptive filtering. On 430×350 sim frames this is
/// ~16× faster to encode than the `image` crate's default ("balanced") compression for files
/// under 1 % larger (1.8 vs 30 ms, 316 vs 313 kB on the 2-core machine): a robot encodes
/// every camera before and after every pick and place, so the default cost more CPU than the
/// server's segmentation.
pub fn encode_png(img: &image::RgbImage) -> Vec<u8> {
    encode_raw(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
    )
}

/// Raw `width`×`height` pixels of `color` (masks are `L8`) as PNG with [`encode_png`]'s
/// settings. Panics if `data` does not hold exactly that many pixels (a caller's bug).
pub fn encode_raw(
    data: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
) -> Vec<u8> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, width, height, color)
        .expect("PNG encoding of a correctly sized buffer into memory cannot fail; this is a bug");
    out
}

/// Writes `img` to `path` as PNG with [`encode_png`]'s settings.
pub fn save_png(img: &image::RgbImage, path: &std::path::Path) -> std::io::Result<()> {
    std::fs::write(path, encode_png(img))
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trips_pixels() {
        let img = image::RgbImage::from_fn(37, 21, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let back = image::load_from_memory(&super::encode_png(&img))
            .expect("decodes")
            .to_rgb8();
        assert_eq!(back, img);
    }
}
