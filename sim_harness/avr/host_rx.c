/*
 * host_rx: the host's side of each emulated car's serial line, for the in-process engine, in C.
 *
 * Decoding a step's bytes of every car in Python (protocol.serial) cost more than stepping their
 * firmware.  This splits each car's output of a step at the 0x00 delimiters and takes what the
 * Python decoder would turn into a Telemetry (and, on request, an Ack) without leaving C: COBS,
 * length, CRC-16/CCITT-FALSE, version, type, payload length and the spec's ranges, with the layout,
 * the limits and the field decoder of the generated udssc_proto.h (protocol/serial_v1.toml).
 * A frame still incomplete at the end of a step is held here until its 0x00 comes.  Everything
 * else -- other messages, any frame failing a check, bytes too long to be a frame -- is passed on,
 * byte for byte and in order, for the Python decoder (protocol.serial.StreamDecoder), which then
 * sees what it would have seen less the frames taken here (and a held frame one step later), so
 * its typed errors and counters stay its own.
 */
#include <stdint.h>
#include <string.h>

#include "../../firmware_zumo/core/udssc_proto.h"

#define HOST_TELEMETRY_FIELDS 20u
#define HOST_MAX_ENCODED (UDSSC_MAX_ENCODED_FRAME_BYTES - 1u)

/* binascii.crc_hqx(data, 0xFFFF): CRC-16/CCITT-FALSE, bitwise (a frame is at most 53 bytes) */
static uint16_t crc16_ccitt_false(const uint8_t *p, uint32_t n) {
    uint16_t crc = 0xFFFFu;
    for (uint32_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)p[i] << 8);
        for (int b = 0; b < 8; b++) {
            uint32_t shifted = (uint32_t)crc << 1;
            crc = (uint16_t)((crc & 0x8000u) ? shifted ^ 0x1021u : shifted);
        }
    }
    return crc;
}

/* COBS-decode a frame without its delimiter (no 0x00 in it: it was split at them) into out; returns
 * the decoded length, or -1 where the cobs package raises (a code byte pointing past the end) */
static int32_t cobs_decode(const uint8_t *in, uint32_t len, uint8_t *out) {
    uint32_t i = 0, o = 0;
    while (i < len) {
        uint32_t code = in[i++];
        if (code == 0 || i + code - 1u > len) return -1;
        for (uint32_t k = 1; k < code; k++) out[o++] = in[i++];
        if (code != 0xFFu && i < len) out[o++] = 0;
    }
    return (int32_t)o;
}

/* the frame's decoded body if protocol.serial.decode_frame would accept it, else NULL */
static const uint8_t *checked_body(const uint8_t *frame, uint32_t len, uint8_t *body, uint32_t *body_len) {
    if (len > HOST_MAX_ENCODED) return NULL;
    int32_t n = cobs_decode(frame, len, body);
    if (n < (int32_t)(UDSSC_HEADER_BYTES + UDSSC_CRC_BYTES) || n > (int32_t)UDSSC_MAX_FRAME_BYTES) return NULL;
    uint16_t crc = (uint16_t)(body[n - 2] | (body[n - 1] << 8));
    if (crc != crc16_ccitt_false(body, (uint32_t)n - 2u)) return NULL;
    if (body[0] != UDSSC_PROTO_VERSION) return NULL;
    *body_len = (uint32_t)n - UDSSC_HEADER_BYTES - UDSSC_CRC_BYTES;
    return body;
}

/* 1 if the frame is a valid telemetry (its fields into tel[0..19], in the spec's order), 2 if a valid
 * ack (with take_ack), else 0 */
static int take_frame(const uint8_t *frame, uint32_t len, int take_ack, int64_t *tel) {
    uint8_t body[2 * UDSSC_MAX_ENCODED_FRAME_BYTES];
    uint32_t payload_len;
    const uint8_t *b = checked_body(frame, len, body, &payload_len);
    if (!b) return 0;
    const uint8_t *payload = b + UDSSC_HEADER_BYTES;
    if (b[1] == UDSSC_MSG_TELEMETRY && payload_len == UDSSC_LEN_TELEMETRY) {
        udssc_telemetry_t m;
        udssc_telemetry_decode(payload, &m);
        if (udssc_telemetry_check_range(&m)) return 0;
        const int64_t v[HOST_TELEMETRY_FIELDS] = {
            m.fw_time_ms, m.enc_left, m.enc_right, m.speed_left_mmps, m.speed_right_mmps,
            m.target_left_mmps, m.target_right_mmps, m.pwm_left, m.pwm_right, m.battery_mv,
            m.status_flags, m.last_cmd_seq, m.err_crc, m.err_framing, m.err_length, m.err_version,
            m.err_unknown_type, m.err_range, m.err_encoder, m.watchdog_trips};
        memcpy(tel, v, sizeof v);
        return 1;
    }
    if (take_ack && b[1] == UDSSC_MSG_ACK && payload_len == UDSSC_LEN_ACK) return 2;
    return 0;
}

/* For each of `count` cars, its bytes data + i * stride (len[i] of them):
 *   in/out: carry + HOST_MAX_ENCODED i, carry_len[i]  the start of a frame whose 0x00 has not come yet
 *           (held here, so the frame can be taken once it is complete);
 *           pending[i]  1 while the Python decoder holds a frame begun earlier (one too long to carry:
 *           it counts it as oversize), so its bytes go there up to the next 0x00
 *   in:  take_ack[i]  1 to take valid acks too (the link ignores them once connected)
 *   out: tel + 20 i the fields of the car's last telemetry taken, taken[2 i] telemetry frames taken,
 *        taken[2 i + 1] acks taken; rest + i * rest_stride the bytes for the Python decoder (rest_len[i]):
 *        whole frames with their 0x00, or the bytes of a frame it holds (pending).  rest_stride must be
 *        at least len[i] + HOST_MAX_ENCODED (a held frame comes out with the next bytes). */
void emu_host_rx_fleet(const uint8_t *data, uint32_t stride, const uint32_t *len, uint32_t count, uint8_t *carry,
                       uint32_t *carry_len, uint8_t *pending, const uint8_t *take_ack, int64_t *tel, uint32_t *taken,
                       uint8_t *rest, uint32_t rest_stride, uint32_t *rest_len) {
    uint8_t frame[2 * HOST_MAX_ENCODED];
    for (uint32_t i = 0; i < count; i++) {
        const uint8_t *d = data + (size_t)i * stride;
        uint8_t *r = rest + (size_t)i * rest_stride;
        uint8_t *c = carry + (size_t)HOST_MAX_ENCODED * i;
        uint32_t n = len[i], at = 0, out = 0;
        taken[2 * i] = taken[2 * i + 1] = 0;
        while (at < n) {
            const uint8_t *z = memchr(d + at, 0, n - at);
            uint32_t end = z ? (uint32_t)(z - d) : n; /* this piece is d[at .. end), its 0x00 at end if z */
            uint32_t piece = end - at;
            if (pending[i]) { /* the Python decoder's frame, to its delimiter */
                memcpy(r + out, d + at, piece + (z ? 1u : 0u));
                out += piece + (z ? 1u : 0u);
                if (z) pending[i] = 0;
            } else if (carry_len[i] + piece > HOST_MAX_ENCODED) { /* too long for any frame: the decoder's */
                memcpy(r + out, c, carry_len[i]);
                memcpy(r + out + carry_len[i], d + at, piece + (z ? 1u : 0u));
                out += carry_len[i] + piece + (z ? 1u : 0u);
                carry_len[i] = 0;
                pending[i] = z ? 0u : 1u;
            } else if (!z) { /* the frame goes on in the next step's bytes */
                memcpy(c + carry_len[i], d + at, piece);
                carry_len[i] += piece;
            } else if (carry_len[i] + piece > 0) { /* a whole frame (an empty one is idle line) */
                memcpy(frame, c, carry_len[i]);
                memcpy(frame + carry_len[i], d + at, piece);
                uint32_t flen = carry_len[i] + piece;
                carry_len[i] = 0;
                int took = take_frame(frame, flen, take_ack[i], tel + (size_t)HOST_TELEMETRY_FIELDS * i);
                if (took) {
                    taken[2 * i + (uint32_t)(took - 1)]++;
                } else {
                    memcpy(r + out, frame, flen);
                    r[out + flen] = 0;
                    out += flen + 1u;
                }
            }
            at = z ? end + 1u : end;
        }
        rest_len[i] = out;
    }
}
