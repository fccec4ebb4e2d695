/*
 * frame_codec: the serial-protocol v1 framing (protocol/serial_v1.toml) without any I/O.
 *   frame = version | type | seq | payload | crc16 LE, CRC-16/CCITT-FALSE over version..payload,
 *   COBS-encoded and terminated by one 0x00.
 * frame_rx_t is the receive-side stream decoder: bytes in, whole checked frames out, and a
 * counter for every way a frame can be bad at this layer (CRC, framing incl. oversize, version).
 * Type, length and range checks belong to the dispatcher (zumo_core.c), which knows the messages.
 */
#ifndef FRAME_CODEC_H
#define FRAME_CODEC_H

#include <stdint.h>

#include "udssc_proto.h"

/* bytes of one COBS-encoded frame before its 0x00 delimiter (the spec's max includes the 0x00) */
#define FRAME_MAX_ENCODED (UDSSC_MAX_ENCODED_FRAME_BYTES - 1u)

uint16_t frame_crc16(const uint8_t *data, uint8_t len);

/* COBS-encode len bytes (len <= 253) into out (room for len + 1 bytes; no delimiter written);
 * returns the encoded length */
uint8_t frame_cobs_encode(const uint8_t *in, uint8_t len, uint8_t *out);

/* COBS-decode in place; returns the decoded length, or -1 when a code byte is 0 or points past
 * the end */
int16_t frame_cobs_decode(uint8_t *buf, uint8_t len);

/* build a complete encoded frame (with the 0x00) from header and payload into out, which needs
 * UDSSC_MAX_ENCODED_FRAME_BYTES of room; returns its length */
uint8_t frame_encode(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t payload_len, uint8_t *out);

typedef enum {
    FRAME_RX_NONE = 0,   /* nothing complete yet (or an idle delimiter) */
    FRAME_RX_FRAME,      /* a frame with good COBS, length, CRC and version is in buf */
    FRAME_RX_DROPPED,    /* a bad frame was dropped and counted */
} frame_rx_result_t;

typedef struct {
    uint8_t buf[FRAME_MAX_ENCODED]; /* encoded bytes, decoded in place once 0x00 arrives */
    uint8_t len;
    uint8_t overflowing;            /* too long: skip to the next delimiter (counted once) */
    uint8_t frame_len;              /* decoded length of the frame in buf after FRAME_RX_FRAME */
    uint16_t err_crc;
    uint16_t err_framing;           /* COBS errors, frames shorter than header + CRC, oversize */
    uint16_t err_version;
} frame_rx_t;

void frame_rx_init(frame_rx_t *rx);

/* feed one byte; after FRAME_RX_FRAME: buf[1] = type, buf[2] = seq, payload at buf + 3,
 * payload length frame_len - 5 */
frame_rx_result_t frame_rx_step(frame_rx_t *rx, uint8_t byte);

#endif /* FRAME_CODEC_H */
