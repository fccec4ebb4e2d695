#include "frame_codec.h"

#define FRAME_OVERHEAD (UDSSC_HEADER_BYTES + UDSSC_CRC_BYTES)

uint16_t frame_crc16(const uint8_t *data, uint8_t len)
{
    /* CRC-16/CCITT-FALSE one byte at a time without a table (no flash for 512 bytes of table):
     * x is the top byte folded with the data; the shifts place poly 0x1021 = x^12 + x^5 + 1. */
    uint16_t crc = 0xFFFFu;
    for (uint8_t i = 0; i < len; i++) {
        uint8_t x = (uint8_t)((crc >> 8) ^ data[i]);
        x ^= (uint8_t)(x >> 4);
        crc = (uint16_t)((crc << 8) ^ ((uint16_t)x << 12) ^ ((uint16_t)x << 5) ^ x);
    }
    return crc;
}

uint8_t frame_cobs_encode(const uint8_t *in, uint8_t len, uint8_t *out)
{
    uint8_t code_pos = 0;
    uint8_t o = 1;
    uint8_t code = 1;
    for (uint8_t i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            code++;
            /* frames are <= 53 bytes, so a 254-byte run (code 0xFF) cannot happen; kept for
             * correctness if the limit ever grows */
            if (code == 0xFFu) {
                out[code_pos] = code;
                code_pos = o++;
                code = 1;
            }
        }
    }
    out[code_pos] = code;
    return o;
}

int16_t frame_cobs_decode(uint8_t *buf, uint8_t len)
{
    uint8_t i = 0;
    uint8_t o = 0;
    while (i < len) {
        uint8_t code = buf[i++];
        if (code == 0 || (uint16_t)i + code - 1u > len) {
            return -1;
        }
        for (uint8_t k = 1; k < code; k++) {
            buf[o++] = buf[i++]; /* o < i always, so decoding in place is safe */
        }
        if (code != 0xFFu && i < len) {
            buf[o++] = 0;
        }
    }
    return o;
}

uint8_t frame_encode(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t payload_len, uint8_t *out)
{
    uint8_t raw[UDSSC_MAX_FRAME_BYTES];
    raw[0] = UDSSC_PROTO_VERSION;
    raw[1] = type;
    raw[2] = seq;
    for (uint8_t i = 0; i < payload_len; i++) {
        raw[UDSSC_HEADER_BYTES + i] = payload[i];
    }
    uint8_t n = (uint8_t)(UDSSC_HEADER_BYTES + payload_len);
    udssc_put_u16(raw + n, frame_crc16(raw, n));
    n = frame_cobs_encode(raw, (uint8_t)(n + UDSSC_CRC_BYTES), out);
    out[n++] = 0;
    return n;
}

void frame_rx_init(frame_rx_t *rx)
{
    rx->len = 0;
    rx->overflowing = 0;
    rx->frame_len = 0;
    rx->err_crc = 0;
    rx->err_framing = 0;
    rx->err_version = 0;
}

static frame_rx_result_t frame_rx_check(frame_rx_t *rx)
{
    int16_t n = frame_cobs_decode(rx->buf, rx->len);
    if (n < (int16_t)FRAME_OVERHEAD) {
        rx->err_framing++;  /* bad COBS, or shorter than header + CRC */
        return FRAME_RX_DROPPED;
    }
    if (n > (int16_t)UDSSC_MAX_FRAME_BYTES) {
        rx->err_framing++;  /* decoded payload longer than any message may be */
        return FRAME_RX_DROPPED;
    }
    uint8_t body = (uint8_t)(n - UDSSC_CRC_BYTES);
    if (udssc_get_u16(rx->buf + body) != frame_crc16(rx->buf, body)) {
        rx->err_crc++;
        return FRAME_RX_DROPPED;
    }
    if (rx->buf[0] != UDSSC_PROTO_VERSION) {
        rx->err_version++;
        return FRAME_RX_DROPPED;
    }
    rx->frame_len = (uint8_t)n;
    return FRAME_RX_FRAME;
}

frame_rx_result_t frame_rx_step(frame_rx_t *rx, uint8_t byte)
{
    if (byte != 0) {
        if (rx->overflowing) {
            return FRAME_RX_NONE;
        }
        if (rx->len >= FRAME_MAX_ENCODED) {
            /* counted once, like the Python StreamDecoder; resynchronise at the next 0x00 */
            rx->overflowing = 1;
            rx->len = 0;
            rx->err_framing++;
            return FRAME_RX_DROPPED;
        }
        rx->buf[rx->len++] = byte;
        return FRAME_RX_NONE;
    }
    uint8_t len = rx->len;
    uint8_t overflowed = rx->overflowing;
    rx->len = 0;
    rx->overflowing = 0;
    if (overflowed || len == 0) {
        return FRAME_RX_NONE; /* end of an already counted overflow, or idle line */
    }
    rx->len = len;
    frame_rx_result_t r = frame_rx_check(rx);
    rx->len = 0;
    return r;
}
