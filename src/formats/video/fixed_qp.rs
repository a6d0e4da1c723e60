//! An OpenH264 encoder at one fixed quantiser, through `openh264-sys2`: the `openh264` crate's
//! safe encoder always runs a rate control, which OpenH264 clamps to quantisers of 12 and above
//! (too coarse for two-plane depth, whose high byte is worth 256 units). Rate control off, the
//! layer's quantiser is used for every macroblock; adaptive quantisation, scene-change and
//! background detection are off, so nothing moves it.

use std::os::raw::{c_int, c_void};
use std::ptr::{addr_of_mut, null_mut};

use openh264_sys2::{
    API, CONSTANT_ID, DynamicAPI, ENCODER_OPTION_TRACE_LEVEL, ISVCEncoder, RC_OFF_MODE,
    SEncParamExt, SFrameBSInfo, SM_SINGLE_SLICE, SSourcePicture, WELS_LOG_QUIET, videoFormatI420,
    videoFrameTypeSkip,
};

/// One encoder instance (single spatial and temporal layer, single slice, no frame skipping).
pub(super) struct FixedQpEncoder {
    api: DynamicAPI,
    encoder: *mut ISVCEncoder,
    info: Box<SFrameBSInfo>,
    width: usize,
    height: usize,
}

// The encoder is owned exclusively (no shared state inside OpenH264 across instances).
unsafe impl Send for FixedQpEncoder {}

fn check(what: &str, code: c_int) -> Result<(), String> {
    if code == 0 {
        Ok(())
    } else {
        Err(format!("OpenH264 {what} failed (code {code})"))
    }
}

impl FixedQpEncoder {
    pub(super) fn new(
        width: usize,
        height: usize,
        fps: f32,
        qp: u8,
        key_frame_interval: u32,
    ) -> Result<FixedQpEncoder, String> {
        let api = DynamicAPI::from_source();
        let mut encoder: *mut ISVCEncoder = null_mut();
        // SAFETY: the OpenH264 API contract: create, then call through the returned vtable
        // with this encoder pointer only; every struct passed is fully initialised.
        unsafe {
            check("create", api.WelsCreateSVCEncoder(&mut encoder))?;
            let this = FixedQpEncoder {
                api,
                encoder,
                info: Box::default(),
                width,
                height,
            };
            let vtbl = &**encoder;
            let mut quiet: c_int = WELS_LOG_QUIET as c_int;
            if let Some(set) = vtbl.SetOption {
                check(
                    "trace level",
                    set(
                        encoder,
                        ENCODER_OPTION_TRACE_LEVEL,
                        addr_of_mut!(quiet).cast::<c_void>(),
                    ),
                )?;
            }
            let mut params = SEncParamExt::default();
            let get_defaults = vtbl.GetDefaultParams.ok_or("no GetDefaultParams")?;
            check("default parameters", get_defaults(encoder, &mut params))?;
            params.iPicWidth = width as c_int;
            params.iPicHeight = height as c_int;
            params.iRCMode = RC_OFF_MODE;
            params.bEnableFrameSkip = false;
            params.fMaxFrameRate = fps;
            params.iTemporalLayerNum = 1;
            params.iSpatialLayerNum = 1;
            params.uiIntraPeriod = key_frame_interval;
            params.iMinQp = c_int::from(qp);
            params.iMaxQp = c_int::from(qp);
            params.bEnableAdaptiveQuant = false;
            params.bEnableBackgroundDetection = false;
            params.bEnableSceneChangeDetect = false;
            params.bEnableDenoise = false;
            params.iMultipleThreadIdc = 1;
            // One SPS/PPS for the whole stream (the MP4 sample description holds one pair).
            params.eSpsPpsIdStrategy = CONSTANT_ID;
            let layer = &mut params.sSpatialLayers[0];
            layer.iVideoWidth = width as c_int;
            layer.iVideoHeight = height as c_int;
            layer.fFrameRate = fps;
            layer.iDLayerQp = c_int::from(qp);
            layer.sSliceArgument.uiSliceMode = SM_SINGLE_SLICE;
            layer.sSliceArgument.uiSliceNum = 1;
            let init = vtbl.InitializeExt.ok_or("no InitializeExt")?;
            check("initialisation", init(encoder, &params))?;
            Ok(this)
        }
    }

    /// Encodes one I420 picture (`width x height` luma, then the two quarter-size chroma
    /// planes); returns its NAL units (Annex-B, with start codes), or an error if the encoder
    /// skipped it.
    pub(super) fn encode(&mut self, i420: &[u8]) -> Result<Vec<&[u8]>, String> {
        let (w, h) = (self.width, self.height);
        let expected = w * h * 3 / 2;
        if i420.len() != expected {
            return Err(format!(
                "picture of {} bytes, expected {expected}",
                i420.len()
            ));
        }
        let base = i420.as_ptr().cast_mut();
        // SAFETY: the planes lie inside `i420` (checked length); OpenH264 only reads them. The
        // bitstream buffers it returns stay valid until the next encode call, which the borrow
        // of `self` in the result prevents.
        unsafe {
            let picture = SSourcePicture {
                iColorFormat: videoFormatI420 as c_int,
                iStride: [w as c_int, (w / 2) as c_int, (w / 2) as c_int, 0],
                pData: [
                    base,
                    base.add(w * h),
                    base.add(w * h + w * h / 4),
                    null_mut(),
                ],
                iPicWidth: w as c_int,
                iPicHeight: h as c_int,
                ..Default::default()
            };
            let vtbl = &**self.encoder;
            let encode = vtbl.EncodeFrame.ok_or("no EncodeFrame")?;
            check("encoding", encode(self.encoder, &picture, &mut *self.info))?;
            if self.info.eFrameType == videoFrameTypeSkip {
                return Err("the encoder skipped a frame".into());
            }
            let mut nals = Vec::new();
            for layer in &self.info.sLayerInfo[..self.info.iLayerNum.max(0) as usize] {
                let mut offset = 0usize;
                for n in 0..layer.iNalCount.max(0) as usize {
                    let len = *layer.pNalLengthInByte.add(n) as usize;
                    nals.push(std::slice::from_raw_parts(layer.pBsBuf.add(offset), len));
                    offset += len;
                }
            }
            Ok(nals)
        }
    }
}

impl FixedQpEncoder {
    /// Makes the next picture an IDR (key) frame.
    pub(super) fn force_key_frame(&mut self) {
        // SAFETY: a live encoder from `new`.
        unsafe {
            if let Some(force) = (**self.encoder).ForceIntraFrame {
                force(self.encoder, true);
            }
        }
    }
}

impl Drop for FixedQpEncoder {
    fn drop(&mut self) {
        // SAFETY: the encoder was created by this API and is destroyed once.
        unsafe {
            if let Some(uninit) = (**self.encoder).Uninitialize {
                uninit(self.encoder);
            }
            self.api.WelsDestroySVCEncoder(self.encoder);
        }
    }
}
