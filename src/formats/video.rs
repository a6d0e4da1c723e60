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

mod fixed_qp;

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

fn image_to_frame(image: &openh264::decoder::DecodedYUV<'_>, rgb: bool) -> DecodedFrame {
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

/// A video's frames by index, decoded on demand: a request decodes forward from the frame
/// after the last one decoded when no key frame lies between, else from the key frame at or
/// before it. Reading in order therefore decodes each frame once; a jump back costs at most one
/// key-frame interval. The whole file is held in memory (H.264 episodes are a few MB).
pub struct VideoFrames {
    path: PathBuf,
    reader: Mp4File,
    track: u32,
    length_size: usize,
    parameter_sets: Vec<u8>,
    /// Frame indices (0-based) of the sync samples, ascending.
    key_frames: Vec<usize>,
    frames: usize,
    decoder: Decoder,
    /// The frame the decoder would output next (`None`: nothing decoded yet).
    next: Option<usize>,
    annex_b: Vec<u8>,
}

impl VideoFrames {
    pub fn open(path: &Path) -> Result<VideoFrames, VideoError> {
        let (reader, track) = open_mp4(path)?;
        let trak = &reader.tracks()[&track].trak;
        let avc = trak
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
        let frames = reader.tracks()[&track].sample_count() as usize;
        // Without a sync sample table every sample is a sync sample (ISO 14496-12).
        let mut key_frames: Vec<usize> = match &trak.mdia.minf.stbl.stss {
            Some(stss) => stss
                .entries
                .iter()
                .map(|&id| (id as usize).saturating_sub(1))
                .filter(|&k| k < frames)
                .collect(),
            None => (0..frames).collect(),
        };
        key_frames.sort_unstable();
        if frames > 0 && key_frames.first() != Some(&0) {
            key_frames.insert(0, 0);
        }
        Ok(VideoFrames {
            path: path.to_path_buf(),
            reader,
            track,
            length_size,
            parameter_sets,
            key_frames,
            frames,
            decoder: new_decoder(path)?,
            next: None,
            annex_b: Vec::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frames in the container.
    pub fn len(&self) -> usize {
        self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Frame `index` (`rgb`: with RGB8 as well as luma).
    pub fn frame(&mut self, index: usize, rgb: bool) -> Result<DecodedFrame, VideoError> {
        if index >= self.frames {
            return Err(VideoError::format(
                &self.path,
                format!("frame {index} of a video of {} frames", self.frames),
            ));
        }
        let key = self.key_frames[self.key_frames.partition_point(|&k| k <= index) - 1];
        let from = match self.next {
            Some(next) if next <= index && next > key => next,
            _ => {
                self.decoder = new_decoder(&self.path)?;
                key
            }
        };
        for k in from..=index {
            self.next = None;
            let want = (k == index).then_some(rgb);
            let (picture, frame) = self.feed(k, want)?;
            self.next = Some(k + 1);
            if k == index {
                return frame.filter(|_| picture).ok_or_else(|| {
                    VideoError::format(
                        &self.path,
                        format!("sample {}: the decoder returned no picture", k + 1),
                    )
                });
            }
        }
        unreachable!("the loop returns at index")
    }

    /// Decodes sample `k` (0-based): whether it completed a picture, and that picture converted
    /// when `convert` says so (`Some(rgb)`).
    fn feed(
        &mut self,
        k: usize,
        convert: Option<bool>,
    ) -> Result<(bool, Option<DecodedFrame>), VideoError> {
        let sample_id = k as u32 + 1;
        let sample = self
            .reader
            .read_sample(self.track, sample_id)
            .map_err(|e| VideoError::format(&self.path, e))?
            .ok_or_else(|| VideoError::format(&self.path, format!("sample {sample_id} missing")))?;
        self.annex_b.clear();
        if k == 0 || sample.is_sync || self.key_frames.binary_search(&k).is_ok() {
            self.annex_b.extend_from_slice(&self.parameter_sets);
        }
        length_prefixed_to_annex_b(&sample.bytes, self.length_size, &mut self.annex_b)
            .map_err(|m| VideoError::format(&self.path, format!("sample {sample_id}: {m}")))?;
        let picture = self
            .decoder
            .decode(&self.annex_b)
            .map_err(|e| VideoError::format(&self.path, format!("sample {sample_id}: {e}")))?;
        Ok(match (picture, convert) {
            (Some(image), Some(rgb)) => (true, Some(image_to_frame(&image, rgb))),
            (picture, _) => (picture.is_some(), None),
        })
    }
}

fn new_decoder(path: &Path) -> Result<Decoder, VideoError> {
    let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
    Decoder::with_api_config(openh264::OpenH264API::from_source(), config)
        .map_err(|e| VideoError::format(path, e))
}

/// Appends the NAL units of a length-prefixed (MP4) sample to `out` with Annex-B start codes.
fn length_prefixed_to_annex_b(
    mut rest: &[u8],
    length_size: usize,
    out: &mut Vec<u8>,
) -> Result<(), String> {
    while !rest.is_empty() {
        if rest.len() < length_size {
            return Err("truncated NAL length".into());
        }
        let n = rest[..length_size]
            .iter()
            .fold(0usize, |acc, b| (acc << 8) | usize::from(*b));
        rest = &rest[length_size..];
        if n > rest.len() {
            return Err(format!("NAL of {n} bytes, {} left", rest.len()));
        }
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(&rest[..n]);
        rest = &rest[n..];
    }
    Ok(())
}

/// Decodes every frame of a video in presentation order, handing each to `each` with its index
/// (`rgb`: also convert to RGB8). Returns the number of frames decoded.
pub fn decode_each(
    path: &Path,
    rgb: bool,
    mut each: impl FnMut(usize, DecodedFrame) -> Result<(), VideoError>,
) -> Result<usize, VideoError> {
    let mut video = VideoFrames::open(path)?;
    let mut index = 0;
    for k in 0..video.frames {
        if let (true, Some(frame)) = video.feed(k, Some(rgb))? {
            each(index, frame)?;
            index += 1;
        }
    }
    let remaining: Vec<DecodedFrame> = video
        .decoder
        .flush_remaining()
        .map_err(|e| VideoError::format(path, e))?
        .iter()
        .map(|image| image_to_frame(image, rgb))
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
    encoder: Backend,
    muxer: mp4::Mp4Writer<BufWriter<std::fs::File>>,
    track_added: bool,
    frames: u64,
    bytes: u64,
    sample: Vec<u8>,
    /// SPS and PPS in Annex-B form (what a decoder needs before a key frame).
    parameter_sets: Vec<u8>,
    readback: Option<Readback>,
}

/// A decoder fed every sample as it is written, so a caller can measure what the video
/// loses against the frames it pushed.
struct Readback {
    decoder: Decoder,
    annex_b: Vec<u8>,
    decoded: std::collections::VecDeque<DecodedFrame>,
}

/// How an [`Mp4H264Writer`] quantises (quantisation parameters run from 0, finest, to 51).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// OpenH264's quality-mode rate control (it keeps quantisers within 12..=42): what the
    /// RH20T fixtures are written with.
    RateControlled,
    /// One quantiser for every macroblock of every frame, a key frame every
    /// `key_frame_interval` frames (random access decodes from the key frame before).
    FixedQp { qp: u8, key_frame_interval: u32 },
}

enum Backend {
    RateControlled(Box<Encoder>),
    FixedQp(fixed_qp::FixedQpEncoder),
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
        Mp4H264Writer::create_with(path, width, height, fps, Encoding::RateControlled)
    }

    /// [`Mp4H264Writer::create`] with the given quantisation.
    pub fn create_with(
        path: &Path,
        width: u32,
        height: u32,
        fps: u32,
        encoding: Encoding,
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
        let encoder = match encoding {
            Encoding::RateControlled => {
                let config = EncoderConfig::new()
                    .max_frame_rate(FrameRate::from_hz(fps as f32))
                    .skip_frames(false)
                    .intra_frame_period(IntraFramePeriod::from_num_frames(30));
                Backend::RateControlled(Box::new(
                    Encoder::with_api_config(openh264::OpenH264API::from_source(), config)
                        .map_err(|e| VideoError::format(path, e))?,
                ))
            }
            Encoding::FixedQp {
                qp,
                key_frame_interval,
            } => {
                if qp > 51 || key_frame_interval == 0 {
                    return Err(VideoError::format(
                        path,
                        format!(
                            "quantiser {qp} every {key_frame_interval} frames (expected 0..=51, a positive interval)"
                        ),
                    ));
                }
                Backend::FixedQp(
                    fixed_qp::FixedQpEncoder::new(
                        width as usize,
                        height as usize,
                        fps as f32,
                        qp,
                        key_frame_interval,
                    )
                    .map_err(|e| VideoError::format(path, e))?,
                )
            }
        };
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
            bytes: 0,
            sample: Vec::new(),
            parameter_sets: Vec::new(),
            readback: None,
        })
    }

    /// Also decodes every frame as it is written (luma only); [`Mp4H264Writer::take_decoded`]
    /// hands them out in order.
    pub fn with_readback(mut self) -> Result<Mp4H264Writer, VideoError> {
        self.readback = Some(Readback {
            decoder: new_decoder(&self.path)?,
            annex_b: Vec::new(),
            decoded: Default::default(),
        });
        Ok(self)
    }

    /// Bytes of the samples written so far (the file is this plus its index).
    pub fn bytes_written(&self) -> u64 {
        self.bytes
    }

    /// Makes the next frame a key frame (an IDR picture: decoding can start there).
    pub fn force_key_frame(&mut self) {
        match &mut self.encoder {
            Backend::RateControlled(encoder) => encoder.force_intra_frame(),
            Backend::FixedQp(encoder) => encoder.force_key_frame(),
        }
    }

    /// The next frame decoded back from the video (with [`Mp4H264Writer::with_readback`]).
    pub fn take_decoded(&mut self) -> Option<DecodedFrame> {
        self.readback.as_mut()?.decoded.pop_front()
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
        let (mut sps, mut pps) = (None, None);
        let mut is_sync = false;
        self.sample.clear();
        let mut take = |nal: &[u8]| {
            let nal = strip_start_code(nal);
            let Some(&header) = nal.first() else { return };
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
        };
        match &mut self.encoder {
            Backend::RateControlled(encoder) => {
                let stream = encoder
                    .encode(yuv)
                    .map_err(|e| VideoError::format(&path, e))?;
                for l in 0..stream.num_layers() {
                    let layer = stream.layer(l).expect("layer below num_layers");
                    for n in 0..layer.nal_count() {
                        take(layer.nal_unit(n).expect("nal below nal_count"));
                    }
                }
            }
            Backend::FixedQp(encoder) => {
                let (y, u, v) = (yuv.y(), yuv.u(), yuv.v());
                let mut i420 = Vec::with_capacity(y.len() + u.len() + v.len());
                i420.extend_from_slice(y);
                i420.extend_from_slice(u);
                i420.extend_from_slice(v);
                for nal in encoder
                    .encode(&i420)
                    .map_err(|e| VideoError::format(&path, e))?
                {
                    take(nal);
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
            for nal in [&sps, &pps] {
                self.parameter_sets.extend_from_slice(&[0, 0, 0, 1]);
                self.parameter_sets.extend_from_slice(nal);
            }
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
        self.bytes += self.sample.len() as u64;
        if let Some(readback) = &mut self.readback {
            readback.annex_b.clear();
            if is_sync {
                readback.annex_b.extend_from_slice(&self.parameter_sets);
            }
            length_prefixed_to_annex_b(&self.sample, 4, &mut readback.annex_b)
                .map_err(|m| VideoError::format(&path, m))?;
            let picture = readback
                .decoder
                .decode(&readback.annex_b)
                .map_err(|e| VideoError::format(&path, format!("reading back: {e}")))?;
            if let Some(image) = picture {
                readback.decoded.push_back(image_to_frame(&image, false));
            }
        }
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

    /// A `w x h` luma picture: a diagonal gradient with a bright square moving 3 px a frame.
    fn picture(w: usize, h: usize, k: usize) -> Vec<u8> {
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let inside = (x + 64 - (3 * k) % 64) % w < 12 && (8..20).contains(&y);
                out[y * w + x] = if inside {
                    235
                } else {
                    ((x + 2 * y) % 200) as u8 + 16
                };
            }
        }
        out
    }

    fn write(path: &Path, frames: usize, encoding: Encoding) -> Vec<DecodedFrame> {
        let (w, h) = (64, 32);
        let mut writer = Mp4H264Writer::create_with(path, w, h, 10, encoding)
            .unwrap()
            .with_readback()
            .unwrap();
        let mut back = Vec::new();
        for k in 0..frames {
            writer
                .push_luma(&picture(w as usize, h as usize, k))
                .unwrap();
            back.extend(writer.take_decoded());
        }
        assert_eq!(writer.finish().unwrap(), frames as u64);
        back
    }

    #[test]
    fn frames_by_index_match_decoding_in_order_from_any_position() {
        let dir = std::env::temp_dir().join(format!("alignsim-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("v.mp4");
        let encoding = Encoding::FixedQp {
            qp: 24,
            key_frame_interval: 10,
        };
        let readback = write(&path, 25, encoding);
        assert!(!path.with_extension("mp4.partial").exists());
        let mut in_order = Vec::new();
        assert_eq!(
            decode_each(&path, false, |k, f| {
                assert_eq!(k, in_order.len());
                in_order.push(f);
                Ok(())
            })
            .unwrap(),
            25
        );
        // What the writer decoded back is what a reader decodes.
        assert_eq!(readback, in_order);
        let mut video = VideoFrames::open(&path).unwrap();
        assert_eq!(video.len(), 25);
        assert_eq!(video.key_frames, vec![0, 10, 20]);
        // Forward within a key-frame interval, across one, backward, repeated, the last.
        for k in [3, 4, 9, 10, 11, 24, 0, 19, 19, 7, 20] {
            assert_eq!(video.frame(k, false).unwrap(), in_order[k], "frame {k}");
        }
        let rgb = video.frame(5, true).unwrap();
        assert_eq!(rgb.rgb.len(), 64 * 32 * 3);
        let err = video.frame(25, false).unwrap_err().to_string();
        assert!(err.contains("frame 25 of a video of 25 frames"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_finest_fixed_quantiser_is_near_lossless_and_coarser_ones_are_not() {
        let dir = std::env::temp_dir().join(format!("alignsim-video-qp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let max_error = |qp: u8| {
            let path = dir.join(format!("qp{qp}.mp4"));
            let back = write(
                &path,
                12,
                Encoding::FixedQp {
                    qp,
                    key_frame_interval: 30,
                },
            );
            assert_eq!(back.len(), 12);
            let bytes = std::fs::metadata(&path).unwrap().len();
            let max = back
                .iter()
                .enumerate()
                .flat_map(|(k, f)| {
                    picture(64, 32, k)
                        .into_iter()
                        .zip(f.luma.clone())
                        .map(|(a, b)| a.abs_diff(b))
                })
                .max()
                .unwrap();
            (max, bytes)
        };
        let (fine, fine_bytes) = max_error(0);
        let (coarse, coarse_bytes) = max_error(36);
        assert!(fine <= 1, "quantiser 0: error up to {fine} levels");
        assert!(coarse > 3, "quantiser 36: error only {coarse} levels");
        assert!(
            fine_bytes > coarse_bytes,
            "{fine_bytes} vs {coarse_bytes} bytes"
        );
        let bad = Mp4H264Writer::create_with(
            &dir.join("bad.mp4"),
            64,
            32,
            10,
            Encoding::FixedQp {
                qp: 52,
                key_frame_interval: 30,
            },
        );
        assert!(bad.is_err_and(|e| e.to_string().contains("quantiser 52")));
        std::fs::remove_dir_all(&dir).ok();
    }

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
