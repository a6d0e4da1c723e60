//! H.264 video in MP4 (RH20T's raw release: `color.mp4`, and `depth.mp4` in the two-plane
//! encoding), read and written with well-kept crates: `mp4` demuxes/muxes, Cisco's OpenH264
//! (the `openh264` crate, built from source) decodes/encodes.
//!
//! Two-plane depth: each video frame is twice the image height; the grayscale top half holds the
//! low byte, the bottom half the high byte (depth = high * 256 + low). The video is lossy, so
//! decoded depth is noisy in the low byte.

use std::io::{BufWriter, Cursor, Seek, Write};
use std::path::{Path, PathBuf};

use bytes::Bytes;
use openh264::decoder::{Decoder, DecoderConfig, Flush};
use openh264::encoder::{Encoder, EncoderConfig, FrameRate, IntraFramePeriod};
use openh264::formats::{RgbSliceU8, YUVBuffer, YUVSource};

/// A video that cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
}

impl VideoError {
    fn format(path: &Path, message: impl std::fmt::Display) -> VideoError {
        VideoError::Format {
            path: path.display().to_string(),
            message: message.to_string(),
        }
    }
}

/// What the container says about a video's H.264 track.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    /// Frames per second the track's timing implies (RH20T's rate varies; use timestamps).
    pub frame_rate: f64,
}

type Mp4File = mp4::Mp4Reader<Cursor<Vec<u8>>>;

/// Container boxes whose children [`check_boxes`] walks.
const CONTAINERS: [&[u8; 4]; 8] = [
    b"moov", b"trak", b"mdia", b"minf", b"stbl", b"dinf", b"edts", b"mvex",
];

/// Checks the box tree before the `mp4` crate parses it: every box at least 8 bytes and inside
/// its parent, and the sample tables' entry counts within their boxes. The crate trusts these
/// fields (a corrupt size can send it into an endless loop or a huge allocation), so a file
/// from a stranger is checked first.
fn check_boxes(data: &[u8], path: &Path) -> Result<(), VideoError> {
    fn walk(data: &[u8], mut offset: usize, end: usize, depth: usize) -> Result<(), String> {
        if depth > 16 {
            return Err("boxes nested deeper than 16".into());
        }
        while offset < end {
            if end - offset < 8 {
                return Err(format!("{} stray bytes at offset {offset}", end - offset));
            }
            let word =
                |at: usize| u32::from_be_bytes(data[at..at + 4].try_into().expect("4 bytes"));
            let mut size = word(offset) as usize;
            let kind: [u8; 4] = data[offset + 4..offset + 8].try_into().expect("4 bytes");
            let mut header = 8;
            if size == 1 {
                if end - offset < 16 {
                    return Err(format!("truncated 64-bit box size at offset {offset}"));
                }
                let large =
                    u64::from_be_bytes(data[offset + 8..offset + 16].try_into().expect("8"));
                size = usize::try_from(large)
                    .map_err(|_| format!("box size {large} at offset {offset}"))?;
                header = 16;
            } else if size == 0 && depth == 0 {
                size = end - offset;
            }
            let name = String::from_utf8_lossy(&kind).to_string();
            if size < header || size > end - offset {
                return Err(format!(
                    "box '{name}' at offset {offset} claims {size} bytes, {} available",
                    end - offset
                ));
            }
            let body = &data[offset + header..offset + size];
            // Sample tables: version/flags (4), [sample size (4) for stsz], count (4), entries.
            let entries = match &kind {
                b"stts" | b"stsc" | b"stco" | b"co64" | b"stss" | b"ctts" => {
                    let per = match &kind {
                        b"stts" | b"ctts" => 8,
                        b"stsc" => 12,
                        b"co64" => 8,
                        _ => 4,
                    };
                    Some((4, per))
                }
                b"stsz" => {
                    let fixed = body
                        .get(4..8)
                        .map(|b| u32::from_be_bytes(b.try_into().expect("4")));
                    Some((8, if fixed == Some(0) { 4 } else { 0 }))
                }
                _ => None,
            };
            if let Some((count_at, per)) = entries {
                let count = body
                    .get(count_at..count_at + 4)
                    .map(|b| u32::from_be_bytes(b.try_into().expect("4")) as usize)
                    .ok_or_else(|| format!("box '{name}' at offset {offset} is truncated"))?;
                let room = body.len().saturating_sub(count_at + 4);
                if count.saturating_mul(per) > room || (per == 0 && count > data.len()) {
                    return Err(format!(
                        "box '{name}' at offset {offset} lists {count} entries in {room} bytes"
                    ));
                }
            }
            if CONTAINERS.contains(&&kind) {
                walk(data, offset + header, offset + size, depth + 1)?;
            }
            offset += size;
        }
        Ok(())
    }
    walk(data, 0, data.len(), 0).map_err(|m| VideoError::format(path, m))
}

fn open_mp4(path: &Path) -> Result<(Mp4File, u32), VideoError> {
    // Read once: the box check and the demuxer work on the same bytes.
    let bytes = std::fs::read(path).map_err(|source| VideoError::Io {
        path: path.display().to_string(),
        source,
    })?;
    check_boxes(&bytes, path)?;
    let size = bytes.len() as u64;
    let reader = mp4::Mp4Reader::read_header(Cursor::new(bytes), size)
        .map_err(|e| VideoError::format(path, e))?;
    let track = reader
        .tracks()
        .values()
        .find(|t| matches!(t.media_type(), Ok(mp4::MediaType::H264)))
        .ok_or_else(|| VideoError::format(path, "no H.264 video track"))?
        .track_id();
    Ok((reader, track))
}

/// Width, height and frame count of a video, from its container (nothing decoded).
pub fn probe(path: &Path) -> Result<VideoInfo, VideoError> {
    let (reader, id) = open_mp4(path)?;
    let track = &reader.tracks()[&id];
    Ok(VideoInfo {
        width: u32::from(track.width()),
        height: u32::from(track.height()),
        frames: track.sample_count() as usize,
        frame_rate: track.frame_rate(),
    })
}

/// One decoded frame: the luma plane (what a grayscale video holds) and, when asked for, RGB8.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedFrame {
    pub width: u32,
    pub height: u32,
    /// Row-major luma, `width * height`.
    pub luma: Vec<u8>,
    /// Row-major RGB8 (empty unless decoded with `rgb`).
    pub rgb: Vec<u8>,
}

fn to_frame(image: &openh264::decoder::DecodedYUV<'_>, rgb: bool) -> DecodedFrame {
    let (width, height) = image.dimensions();
    let (stride, _, _) = image.strides();
    let y = image.y();
    let mut luma = Vec::with_capacity(width * height);
    for row in 0..height {
        luma.extend_from_slice(&y[row * stride..row * stride + width]);
    }
    let rgb = if rgb {
        let mut out = vec![0; width * height * 3];
        image.write_rgb8(&mut out);
        out
    } else {
        Vec::new()
    };
    DecodedFrame {
        width: width as u32,
        height: height as u32,
        luma,
        rgb,
    }
}

/// Decodes every frame of a video in presentation order, handing each to `each` with its index
/// (`rgb`: also convert to RGB8). Returns the number of frames decoded.
pub fn decode_each(
    path: &Path,
    rgb: bool,
    mut each: impl FnMut(usize, DecodedFrame) -> Result<(), VideoError>,
) -> Result<usize, VideoError> {
    let (mut reader, id) = open_mp4(path)?;
    let track = &reader.tracks()[&id];
    let avc = track
        .trak
        .mdia
        .minf
        .stbl
        .stsd
        .avc1
        .as_ref()
        .ok_or_else(|| VideoError::format(path, "no avc1 sample description"))?;
    let length_size = usize::from(avc.avcc.length_size_minus_one & 3) + 1;
    let mut parameter_sets = Vec::new();
    for nal in avc
        .avcc
        .sequence_parameter_sets
        .iter()
        .chain(&avc.avcc.picture_parameter_sets)
    {
        parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
        parameter_sets.extend_from_slice(&nal.bytes);
    }
    let samples = track.sample_count();
    let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
    let mut decoder = Decoder::with_api_config(openh264::OpenH264API::from_source(), config)
        .map_err(|e| VideoError::format(path, e))?;
    let mut annex_b = Vec::new();
    let mut index = 0;
    for sample_id in 1..=samples {
        let Some(sample) = reader
            .read_sample(id, sample_id)
            .map_err(|e| VideoError::format(path, e))?
        else {
            continue;
        };
        annex_b.clear();
        if sample_id == 1 || sample.is_sync {
            annex_b.extend_from_slice(&parameter_sets);
        }
        let mut rest = &sample.bytes[..];
        while !rest.is_empty() {
            if rest.len() < length_size {
                return Err(VideoError::format(
                    path,
                    format!("sample {sample_id}: truncated NAL length"),
                ));
            }
            let n = rest[..length_size]
                .iter()
                .fold(0usize, |acc, b| (acc << 8) | usize::from(*b));
            rest = &rest[length_size..];
            if n > rest.len() {
                return Err(VideoError::format(
                    path,
                    format!("sample {sample_id}: NAL of {n} bytes, {} left", rest.len()),
                ));
            }
            annex_b.extend_from_slice(&[0, 0, 0, 1]);
            annex_b.extend_from_slice(&rest[..n]);
            rest = &rest[n..];
        }
        let decoded = decoder
            .decode(&annex_b)
            .map_err(|e| VideoError::format(path, format!("sample {sample_id}: {e}")))?;
        if let Some(image) = decoded {
            each(index, to_frame(&image, rgb))?;
            index += 1;
        }
    }
    let remaining: Vec<DecodedFrame> = decoder
        .flush_remaining()
        .map_err(|e| VideoError::format(path, e))?
        .iter()
        .map(|image| to_frame(image, rgb))
        .collect();
    for frame in remaining {
        each(index, frame)?;
        index += 1;
    }
    Ok(index)
}

/// Depth (uint16) from a two-plane frame of `width x 2*height` luma.
pub fn depth_from_planes(luma: &[u8], width: u32, height: u32) -> Vec<u16> {
    let n = (width * height) as usize;
    let (low, high) = luma.split_at(n);
    low.iter()
        .zip(&high[..n])
        .map(|(&l, &h)| u16::from(h) << 8 | u16::from(l))
        .collect()
}

/// A two-plane frame (`width x 2*height` luma: low bytes on top, high bytes below) of depth.
pub fn planes_from_depth(depth: &[u16]) -> Vec<u8> {
    let mut out: Vec<u8> = depth.iter().map(|d| (d & 0xff) as u8).collect();
    out.extend(depth.iter().map(|d| (d >> 8) as u8));
    out
}

/// Writes an H.264 MP4 frame by frame (constant frame rate: frame i is presented at exactly
/// i / fps, timescale = fps). Frames go to `PATH.partial`, renamed on
/// [`Mp4H264Writer::finish`], so a failed write leaves nothing under `PATH`.
pub struct Mp4H264Writer {
    path: PathBuf,
    partial: PathBuf,
    width: u32,
    height: u32,
    fps: u32,
    encoder: Encoder,
    muxer: mp4::Mp4Writer<BufWriter<std::fs::File>>,
    track_added: bool,
    frames: u64,
    sample: Vec<u8>,
}

impl Mp4H264Writer {
    /// OpenH264's default rate control (its quality mode); measured on the two-plane depth
    /// fixture: luma within 1 level for 95 % of pixels, the high plane within 1 everywhere.
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<Mp4H264Writer, VideoError> {
        if !width.is_multiple_of(2)
            || !height.is_multiple_of(2)
            || width == 0
            || height == 0
            || fps == 0
        {
            return Err(VideoError::format(
                path,
                format!(
                    "H.264 needs even, non-zero sizes and a frame rate (got {width}x{height} at {fps} fps)"
                ),
            ));
        }
        let config = EncoderConfig::new()
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .skip_frames(false)
            .intra_frame_period(IntraFramePeriod::from_num_frames(30));
        let encoder = Encoder::with_api_config(openh264::OpenH264API::from_source(), config)
            .map_err(|e| VideoError::format(path, e))?;
        let partial = path.with_extension("mp4.partial");
        let file = std::fs::File::create(&partial).map_err(|source| VideoError::Io {
            path: partial.display().to_string(),
            source,
        })?;
        let fourcc = |s: &str| s.parse::<mp4::FourCC>().expect("four ASCII characters");
        let muxer = mp4::Mp4Writer::write_start(
            BufWriter::new(file),
            &mp4::Mp4Config {
                major_brand: fourcc("isom"),
                minor_version: 512,
                compatible_brands: ["isom", "iso2", "avc1", "mp41"].map(fourcc).to_vec(),
                timescale: fps,
            },
        )
        .map_err(|e| VideoError::format(path, e))?;
        Ok(Mp4H264Writer {
            path: path.to_path_buf(),
            partial,
            width,
            height,
            fps,
            encoder,
            muxer,
            track_added: false,
            frames: 0,
            sample: Vec::new(),
        })
    }

    /// Appends an RGB8 frame (`width x height`).
    pub fn push_rgb(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let (w, h) = (self.width as usize, self.height as usize);
        if rgb.len() != w * h * 3 {
            return Err(VideoError::format(
                &self.path,
                format!("frame of {} bytes, expected {w}x{h}x3", rgb.len()),
            ));
        }
        let yuv = YUVBuffer::from_rgb8_source(RgbSliceU8::new(rgb, (w, h)));
        self.encode(&yuv)
    }

    /// Appends a grayscale frame (`width x height` luma; chroma neutral).
    pub fn push_luma(&mut self, luma: &[u8]) -> Result<(), VideoError> {
        let (w, h) = (self.width as usize, self.height as usize);
        if luma.len() != w * h {
            return Err(VideoError::format(
                &self.path,
                format!("frame of {} bytes, expected {w}x{h}", luma.len()),
            ));
        }
        let mut yuv = Vec::with_capacity(w * h * 3 / 2);
        yuv.extend_from_slice(luma);
        yuv.resize(w * h * 3 / 2, 128);
        self.encode(&YUVBuffer::from_vec(yuv, w, h))
    }

    fn encode(&mut self, yuv: &YUVBuffer) -> Result<(), VideoError> {
        let path = self.path.clone();
        let stream = self
            .encoder
            .encode(yuv)
            .map_err(|e| VideoError::format(&path, e))?;
        let (mut sps, mut pps) = (None, None);
        let mut is_sync = false;
        self.sample.clear();
        for l in 0..stream.num_layers() {
            let layer = stream.layer(l).expect("layer below num_layers");
            for n in 0..layer.nal_count() {
                let nal = strip_start_code(layer.nal_unit(n).expect("nal below nal_count"));
                let Some(&header) = nal.first() else { continue };
                match header & 0x1f {
                    7 => sps = Some(nal.to_vec()),
                    8 => pps = Some(nal.to_vec()),
                    kind => {
                        is_sync |= kind == 5;
                        self.sample
                            .extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        self.sample.extend_from_slice(nal);
                    }
                }
            }
        }
        if !self.track_added {
            let (Some(sps), Some(pps)) = (sps, pps) else {
                return Err(VideoError::format(
                    &path,
                    "the first encoded frame carries no SPS/PPS",
                ));
            };
            self.muxer
                .add_track(&mp4::TrackConfig {
                    track_type: mp4::TrackType::Video,
                    timescale: self.fps,
                    language: "und".into(),
                    media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                        width: self.width as u16,
                        height: self.height as u16,
                        seq_param_set: sps,
                        pic_param_set: pps,
                    }),
                })
                .map_err(|e| VideoError::format(&path, e))?;
            self.track_added = true;
        }
        if self.sample.is_empty() {
            return Err(VideoError::format(
                &path,
                format!("the encoder skipped frame {}", self.frames),
            ));
        }
        self.muxer
            .write_sample(
                1,
                &mp4::Mp4Sample {
                    start_time: self.frames,
                    duration: 1,
                    rendering_offset: 0,
                    is_sync,
                    bytes: Bytes::copy_from_slice(&self.sample),
                },
            )
            .map_err(|e| VideoError::format(&path, e))?;
        self.frames += 1;
        Ok(())
    }

    /// Writes the index and renames the file into place; returns the frame count.
    pub fn finish(mut self) -> Result<u64, VideoError> {
        let path = self.path.clone();
        self.muxer
            .write_end()
            .map_err(|e| VideoError::format(&path, e))?;
        let mut file = self.muxer.into_writer();
        file.flush()
            .and_then(|()| file.stream_position().map(|_| ()))
            .map_err(|source| VideoError::Io {
                path: self.partial.display().to_string(),
                source,
            })?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|source| VideoError::Io {
            path: self.path.display().to_string(),
            source,
        })?;
        Ok(self.frames)
    }
}

/// A NAL unit without its Annex-B start code (`00 00 01` or `00 00 00 01`).
fn strip_start_code(nal: &[u8]) -> &[u8] {
    if nal.starts_with(&[0, 0, 0, 1]) {
        &nal[4..]
    } else if nal.starts_with(&[0, 0, 1]) {
        &nal[3..]
    } else {
        nal
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_planes_round_trip_every_value() {
        let depth: Vec<u16> = (0..=u16::MAX).step_by(7).collect();
        let planes = planes_from_depth(&depth);
        assert_eq!(planes.len(), depth.len() * 2);
        assert_eq!(depth_from_planes(&planes, depth.len() as u32, 1), depth);
        // Low byte on top.
        assert_eq!(planes[1], 7);
        assert_eq!(planes[depth.len() + 37], ((37u32 * 7) >> 8) as u8);
    }
}
