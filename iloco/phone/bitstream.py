"""Just enough H.264 bitstream reading to cut pictures and know their size before decoding.

The server must close a picture the moment its last slice arrives (``first_mb_in_slice``)
and must record the colour calibration for the picture size before the first picture (the
SPS's size, cropping included). Everything else is left to the decoder.
"""

from __future__ import annotations

NAL_SLICE = 1
NAL_IDR = 5
NAL_SPS = 7
NAL_PPS = 8
VCL_TYPES = frozenset(range(1, 6))


class BitstreamError(ValueError):
    """A NAL unit too short or malformed for the field asked for."""


def nal_payload(nal: bytes) -> bytes:
    """The NAL unit without its Annex-B start code (3 or 4 bytes), header byte first."""
    if nal.startswith(b"\x00\x00\x00\x01"):
        return nal[4:]
    if nal.startswith(b"\x00\x00\x01"):
        return nal[3:]
    raise BitstreamError("NAL unit does not start with an Annex-B start code")


def nal_unit_type(nal: bytes) -> int:
    payload = nal_payload(nal)
    if not payload:
        raise BitstreamError("empty NAL unit")
    if payload[0] & 0x80:
        raise BitstreamError("forbidden_zero_bit is set")
    return payload[0] & 0x1F


def _unescape(data: bytes) -> bytes:
    """Remove emulation-prevention bytes (00 00 03 -> 00 00)."""
    if b"\x00\x00\x03" not in data:
        return data
    out = bytearray()
    zeros = 0
    for byte in data:
        if zeros >= 2 and byte == 3:
            zeros = 0
            continue
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


class BitReader:
    """MSB-first bits with Exp-Golomb codes, over an RBSP (already unescaped)."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._pos = 0

    def bit(self) -> int:
        byte, offset = divmod(self._pos, 8)
        if byte >= len(self._data):
            raise BitstreamError("read past the end of the NAL unit")
        self._pos += 1
        return (self._data[byte] >> (7 - offset)) & 1

    def bits(self, n: int) -> int:
        value = 0
        for _ in range(n):
            value = (value << 1) | self.bit()
        return value

    def ue(self) -> int:
        zeros = 0
        while self.bit() == 0:
            zeros += 1
            if zeros > 31:
                raise BitstreamError("Exp-Golomb code longer than 32 bits")
        return (1 << zeros) - 1 + self.bits(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k % 2 else -(k // 2)


def first_mb_in_slice(nal: bytes) -> int:
    """The slice header's first field: 0 for a picture's first slice."""
    payload = nal_payload(nal)
    return BitReader(_unescape(payload[1:16])).ue()


_HIGH_PROFILES = frozenset({100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135})


def sps_picture_size(nal: bytes) -> tuple[int, int]:
    """The decoded picture's (width, height) in pixels from an SPS, frame cropping applied."""
    payload = nal_payload(nal)
    if not payload or payload[0] & 0x1F != NAL_SPS:
        raise BitstreamError("not an SPS")
    r = BitReader(_unescape(payload[1:]))
    profile_idc = r.bits(8)
    r.bits(16)  # constraint flags, level_idc
    r.ue()  # seq_parameter_set_id
    chroma_format_idc = 1
    separate_colour_plane = 0
    if profile_idc in _HIGH_PROFILES:
        chroma_format_idc = r.ue()
        if chroma_format_idc == 3:
            separate_colour_plane = r.bit()
        r.ue()  # bit_depth_luma_minus8
        r.ue()  # bit_depth_chroma_minus8
        r.bit()  # qpprime_y_zero_transform_bypass_flag
        if r.bit():  # seq_scaling_matrix_present_flag
            for i in range(8 if chroma_format_idc != 3 else 12):
                if r.bit():
                    _skip_scaling_list(r, 16 if i < 6 else 64)
    r.ue()  # log2_max_frame_num_minus4
    poc_type = r.ue()
    if poc_type == 0:
        r.ue()
    elif poc_type == 1:
        r.bit()
        r.se()
        r.se()
        for _ in range(r.ue()):
            r.se()
    r.ue()  # max_num_ref_frames
    r.bit()  # gaps_in_frame_num_value_allowed_flag
    width_mbs = r.ue() + 1
    height_map_units = r.ue() + 1
    frame_mbs_only = r.bit()
    if not frame_mbs_only:
        r.bit()  # mb_adaptive_frame_field_flag
    r.bit()  # direct_8x8_inference_flag
    width = width_mbs * 16
    height = height_map_units * 16 * (2 - frame_mbs_only)
    if r.bit():  # frame_cropping_flag
        left, right, top, bottom = r.ue(), r.ue(), r.ue(), r.ue()
        if chroma_format_idc == 0 or separate_colour_plane:
            crop_x, crop_y = 1, 2 - frame_mbs_only
        else:
            sub_w = 2 if chroma_format_idc in (1, 2) else 1
            sub_h = 2 if chroma_format_idc == 1 else 1
            crop_x, crop_y = sub_w, sub_h * (2 - frame_mbs_only)
        width -= crop_x * (left + right)
        height -= crop_y * (top + bottom)
    if width <= 0 or height <= 0:
        raise BitstreamError(f"SPS gives an empty picture ({width}x{height})")
    return width, height


def _skip_scaling_list(r: BitReader, size: int) -> None:
    last, next_ = 8, 8
    for _ in range(size):
        if next_ != 0:
            next_ = (last + r.se() + 256) % 256
        last = next_ if next_ != 0 else last
