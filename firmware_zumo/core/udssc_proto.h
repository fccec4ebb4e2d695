/* generated from protocol/serial_v1.toml by protocol/gen.py -- do not edit */
#ifndef UDSSC_PROTO_H
#define UDSSC_PROTO_H

#include <stdint.h>

#define UDSSC_PROTO_VERSION 1u
#define UDSSC_HEADER_BYTES 3u
#define UDSSC_CRC_BYTES 2u
#define UDSSC_MAX_PAYLOAD_BYTES 48u
#define UDSSC_MAX_FRAME_BYTES (UDSSC_HEADER_BYTES + UDSSC_MAX_PAYLOAD_BYTES + UDSSC_CRC_BYTES)
#define UDSSC_MAX_ENCODED_FRAME_BYTES 55u

/* nack reasons */
#define UDSSC_NACK_OUT_OF_RANGE 1u
#define UDSSC_NACK_BAD_LENGTH 2u
#define UDSSC_NACK_UNKNOWN_TYPE 3u
#define UDSSC_NACK_INVALID_STATE 4u

/* telemetry status_flags bits */
#define UDSSC_STATUS_WATCHDOG_TRIPPED 0x0001u
#define UDSSC_STATUS_MOTORS_ENABLED 0x0002u
#define UDSSC_STATUS_SATURATED_LEFT 0x0004u
#define UDSSC_STATUS_SATURATED_RIGHT 0x0008u
#define UDSSC_STATUS_LOW_BATTERY 0x0010u
#define UDSSC_STATUS_RX_OVERFLOW 0x0020u
#define UDSSC_STATUS_BOOTED 0x0040u
#define UDSSC_STATUS_WHEELS_CALIBRATED 0x0080u

/* defaults after reset */
#define UDSSC_DEFAULT_KP_MILLI 600u
#define UDSSC_DEFAULT_WATCHDOG_MS 200u
#define UDSSC_DEFAULT_TELEMETRY_HZ 50u
#define UDSSC_DEFAULT_WHEEL_SCALE 10000u
#define UDSSC_DEFAULT_CMD_GAIN 10000u

/* little-endian field access: explicit byte order, never packed structs */
static inline void udssc_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void udssc_put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t udssc_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static inline uint32_t udssc_get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* set_wheel_speeds (0x01, host_to_fw): Desired wheel speeds; (re)arms the command watchdog and resumes after a trip. */
#define UDSSC_MSG_SET_WHEEL_SPEEDS 0x01u
#define UDSSC_LEN_SET_WHEEL_SPEEDS 4u
#define UDSSC_ACK_SET_WHEEL_SPEEDS 1u
#define UDSSC_SET_WHEEL_SPEEDS_LEFT_MMPS_MIN -800  /* [mm/s] x1 */
#define UDSSC_SET_WHEEL_SPEEDS_LEFT_MMPS_MAX 800
#define UDSSC_SET_WHEEL_SPEEDS_RIGHT_MMPS_MIN -800  /* [mm/s] x1 */
#define UDSSC_SET_WHEEL_SPEEDS_RIGHT_MMPS_MAX 800
typedef struct {
    int16_t left_mmps;  /* [mm/s] */
    int16_t right_mmps;  /* [mm/s] */
} udssc_set_wheel_speeds_t;
static inline uint8_t udssc_set_wheel_speeds_encode(const udssc_set_wheel_speeds_t *m, uint8_t *buf) {
    udssc_put_u16(buf + 0, (uint16_t)m->left_mmps);
    udssc_put_u16(buf + 2, (uint16_t)m->right_mmps);
    return 4u;
}
static inline void udssc_set_wheel_speeds_decode(const uint8_t *buf, udssc_set_wheel_speeds_t *m) {
    m->left_mmps = (int16_t)udssc_get_u16(buf + 0);
    m->right_mmps = (int16_t)udssc_get_u16(buf + 2);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_set_wheel_speeds_check_range(const udssc_set_wheel_speeds_t *m) {
    if (m->left_mmps < UDSSC_SET_WHEEL_SPEEDS_LEFT_MMPS_MIN || m->left_mmps > UDSSC_SET_WHEEL_SPEEDS_LEFT_MMPS_MAX) return 1u;
    if (m->right_mmps < UDSSC_SET_WHEEL_SPEEDS_RIGHT_MMPS_MIN || m->right_mmps > UDSSC_SET_WHEEL_SPEEDS_RIGHT_MMPS_MAX) return 2u;
    return 0u;
}

/* stop (0x02, host_to_fw): Both wheels to zero now (targets and PWM). */
#define UDSSC_MSG_STOP 0x02u
#define UDSSC_LEN_STOP 0u
#define UDSSC_ACK_STOP 1u
typedef struct {
    uint8_t unused_;
} udssc_stop_t;
static inline uint8_t udssc_stop_encode(const udssc_stop_t *m, uint8_t *buf) {
    (void)m; (void)buf;
    return 0u;
}
static inline void udssc_stop_decode(const uint8_t *buf, udssc_stop_t *m) {
    (void)buf; m->unused_ = 0;
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_stop_check_range(const udssc_stop_t *m) {
    (void)m;
    return 0u;
}

/* configure (0x03, host_to_fw): Wheel-loop gain, command-watchdog timeout and telemetry rate. */
#define UDSSC_MSG_CONFIGURE 0x03u
#define UDSSC_LEN_CONFIGURE 5u
#define UDSSC_ACK_CONFIGURE 1u
#define UDSSC_CONFIGURE_KP_MILLI_MIN 0  /* [duty/(mm/s)] x0.001 */
#define UDSSC_CONFIGURE_KP_MILLI_MAX 5000
#define UDSSC_CONFIGURE_WATCHDOG_MS_MIN 50  /* [ms] x1 */
#define UDSSC_CONFIGURE_WATCHDOG_MS_MAX 2000
#define UDSSC_CONFIGURE_TELEMETRY_HZ_MIN 1  /* [Hz] x1 */
#define UDSSC_CONFIGURE_TELEMETRY_HZ_MAX 100
typedef struct {
    uint16_t kp_milli;  /* [duty/(mm/s)] */
    uint16_t watchdog_ms;  /* [ms] */
    uint8_t telemetry_hz;  /* [Hz] */
} udssc_configure_t;
static inline uint8_t udssc_configure_encode(const udssc_configure_t *m, uint8_t *buf) {
    udssc_put_u16(buf + 0, (uint16_t)m->kp_milli);
    udssc_put_u16(buf + 2, (uint16_t)m->watchdog_ms);
    buf[4] = (uint8_t)m->telemetry_hz;
    return 5u;
}
static inline void udssc_configure_decode(const uint8_t *buf, udssc_configure_t *m) {
    m->kp_milli = (uint16_t)udssc_get_u16(buf + 0);
    m->watchdog_ms = (uint16_t)udssc_get_u16(buf + 2);
    m->telemetry_hz = (uint8_t)buf[4];
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_configure_check_range(const udssc_configure_t *m) {
    if (m->kp_milli > UDSSC_CONFIGURE_KP_MILLI_MAX) return 1u;
    if (m->watchdog_ms < UDSSC_CONFIGURE_WATCHDOG_MS_MIN || m->watchdog_ms > UDSSC_CONFIGURE_WATCHDOG_MS_MAX) return 2u;
    if (m->telemetry_hz < UDSSC_CONFIGURE_TELEMETRY_HZ_MIN || m->telemetry_hz > UDSSC_CONFIGURE_TELEMETRY_HZ_MAX) return 3u;
    return 0u;
}

/* ping (0x04, host_to_fw): Answered by pong with the same token (round-trip latency). */
#define UDSSC_MSG_PING 0x04u
#define UDSSC_LEN_PING 4u
#define UDSSC_ACK_PING 0u
#define UDSSC_PING_TOKEN_MIN 0UL  /* [] x1 */
#define UDSSC_PING_TOKEN_MAX 4294967295UL
typedef struct {
    uint32_t token;  /* [] */
} udssc_ping_t;
static inline uint8_t udssc_ping_encode(const udssc_ping_t *m, uint8_t *buf) {
    udssc_put_u32(buf + 0, (uint32_t)m->token);
    return 4u;
}
static inline void udssc_ping_decode(const uint8_t *buf, udssc_ping_t *m) {
    m->token = (uint32_t)udssc_get_u32(buf + 0);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_ping_check_range(const udssc_ping_t *m) {
    (void)m;
    return 0u;
}

/* enter_bootloader (0x05, host_to_fw): Write the Caterina key and let the hardware watchdog reset into the bootloader. */
#define UDSSC_MSG_ENTER_BOOTLOADER 0x05u
#define UDSSC_LEN_ENTER_BOOTLOADER 2u
#define UDSSC_ACK_ENTER_BOOTLOADER 1u
#define UDSSC_ENTER_BOOTLOADER_MAGIC_MIN 45063  /* [] x1 */
#define UDSSC_ENTER_BOOTLOADER_MAGIC_MAX 45063
typedef struct {
    uint16_t magic;  /* [] */
} udssc_enter_bootloader_t;
static inline uint8_t udssc_enter_bootloader_encode(const udssc_enter_bootloader_t *m, uint8_t *buf) {
    udssc_put_u16(buf + 0, (uint16_t)m->magic);
    return 2u;
}
static inline void udssc_enter_bootloader_decode(const uint8_t *buf, udssc_enter_bootloader_t *m) {
    m->magic = (uint16_t)udssc_get_u16(buf + 0);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_enter_bootloader_check_range(const udssc_enter_bootloader_t *m) {
    if (m->magic < UDSSC_ENTER_BOOTLOADER_MAGIC_MIN || m->magic > UDSSC_ENTER_BOOTLOADER_MAGIC_MAX) return 1u;
    return 0u;
}

/* request_hello (0x06, host_to_fw): Asks for a hello frame (a host that connects after boot missed the first one). */
#define UDSSC_MSG_REQUEST_HELLO 0x06u
#define UDSSC_LEN_REQUEST_HELLO 0u
#define UDSSC_ACK_REQUEST_HELLO 0u
typedef struct {
    uint8_t unused_;
} udssc_request_hello_t;
static inline uint8_t udssc_request_hello_encode(const udssc_request_hello_t *m, uint8_t *buf) {
    (void)m; (void)buf;
    return 0u;
}
static inline void udssc_request_hello_decode(const uint8_t *buf, udssc_request_hello_t *m) {
    (void)buf; m->unused_ = 0;
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_request_hello_check_range(const udssc_request_hello_t *m) {
    (void)m;
    return 0u;
}

/* configure_wheels (0x07, host_to_fw): Per-wheel calibration: speeds in ground mm/s (wheel scale), command gain to the loop target. */
#define UDSSC_MSG_CONFIGURE_WHEELS 0x07u
#define UDSSC_LEN_CONFIGURE_WHEELS 8u
#define UDSSC_ACK_CONFIGURE_WHEELS 1u
#define UDSSC_CONFIGURE_WHEELS_LEFT_WHEEL_SCALE_MIN 5000  /* [ground mm per nominal mm] x0.0001 */
#define UDSSC_CONFIGURE_WHEELS_LEFT_WHEEL_SCALE_MAX 20000
#define UDSSC_CONFIGURE_WHEELS_RIGHT_WHEEL_SCALE_MIN 5000  /* [ground mm per nominal mm] x0.0001 */
#define UDSSC_CONFIGURE_WHEELS_RIGHT_WHEEL_SCALE_MAX 20000
#define UDSSC_CONFIGURE_WHEELS_LEFT_CMD_GAIN_MIN 5000  /* [loop target per commanded mm/s] x0.0001 */
#define UDSSC_CONFIGURE_WHEELS_LEFT_CMD_GAIN_MAX 20000
#define UDSSC_CONFIGURE_WHEELS_RIGHT_CMD_GAIN_MIN 5000  /* [loop target per commanded mm/s] x0.0001 */
#define UDSSC_CONFIGURE_WHEELS_RIGHT_CMD_GAIN_MAX 20000
typedef struct {
    uint16_t left_wheel_scale;  /* [ground mm per nominal mm] */
    uint16_t right_wheel_scale;  /* [ground mm per nominal mm] */
    uint16_t left_cmd_gain;  /* [loop target per commanded mm/s] */
    uint16_t right_cmd_gain;  /* [loop target per commanded mm/s] */
} udssc_configure_wheels_t;
static inline uint8_t udssc_configure_wheels_encode(const udssc_configure_wheels_t *m, uint8_t *buf) {
    udssc_put_u16(buf + 0, (uint16_t)m->left_wheel_scale);
    udssc_put_u16(buf + 2, (uint16_t)m->right_wheel_scale);
    udssc_put_u16(buf + 4, (uint16_t)m->left_cmd_gain);
    udssc_put_u16(buf + 6, (uint16_t)m->right_cmd_gain);
    return 8u;
}
static inline void udssc_configure_wheels_decode(const uint8_t *buf, udssc_configure_wheels_t *m) {
    m->left_wheel_scale = (uint16_t)udssc_get_u16(buf + 0);
    m->right_wheel_scale = (uint16_t)udssc_get_u16(buf + 2);
    m->left_cmd_gain = (uint16_t)udssc_get_u16(buf + 4);
    m->right_cmd_gain = (uint16_t)udssc_get_u16(buf + 6);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_configure_wheels_check_range(const udssc_configure_wheels_t *m) {
    if (m->left_wheel_scale < UDSSC_CONFIGURE_WHEELS_LEFT_WHEEL_SCALE_MIN || m->left_wheel_scale > UDSSC_CONFIGURE_WHEELS_LEFT_WHEEL_SCALE_MAX) return 1u;
    if (m->right_wheel_scale < UDSSC_CONFIGURE_WHEELS_RIGHT_WHEEL_SCALE_MIN || m->right_wheel_scale > UDSSC_CONFIGURE_WHEELS_RIGHT_WHEEL_SCALE_MAX) return 2u;
    if (m->left_cmd_gain < UDSSC_CONFIGURE_WHEELS_LEFT_CMD_GAIN_MIN || m->left_cmd_gain > UDSSC_CONFIGURE_WHEELS_LEFT_CMD_GAIN_MAX) return 3u;
    if (m->right_cmd_gain < UDSSC_CONFIGURE_WHEELS_RIGHT_CMD_GAIN_MIN || m->right_cmd_gain > UDSSC_CONFIGURE_WHEELS_RIGHT_CMD_GAIN_MAX) return 4u;
    return 0u;
}

/* hello (0x81, fw_to_host): Sent at boot and on request_hello. */
#define UDSSC_MSG_HELLO 0x81u
#define UDSSC_LEN_HELLO 9u
#define UDSSC_ACK_HELLO 0u
#define UDSSC_HELLO_PROTOCOL_VERSION_MIN 0  /* [] x1 */
#define UDSSC_HELLO_PROTOCOL_VERSION_MAX 255
#define UDSSC_HELLO_FW_MAJOR_MIN 0  /* [] x1 */
#define UDSSC_HELLO_FW_MAJOR_MAX 255
#define UDSSC_HELLO_FW_MINOR_MIN 0  /* [] x1 */
#define UDSSC_HELLO_FW_MINOR_MAX 255
#define UDSSC_HELLO_FW_PATCH_MIN 0  /* [] x1 */
#define UDSSC_HELLO_FW_PATCH_MAX 255
#define UDSSC_HELLO_BUILD_ID_MIN 0UL  /* [] x1 */
#define UDSSC_HELLO_BUILD_ID_MAX 4294967295UL
#define UDSSC_HELLO_RESET_CAUSE_MIN 0  /* [MCUSR bits] x1 */
#define UDSSC_HELLO_RESET_CAUSE_MAX 255
typedef struct {
    uint8_t protocol_version;  /* [] */
    uint8_t fw_major;  /* [] */
    uint8_t fw_minor;  /* [] */
    uint8_t fw_patch;  /* [] */
    uint32_t build_id;  /* [] */
    uint8_t reset_cause;  /* [MCUSR bits] */
} udssc_hello_t;
static inline uint8_t udssc_hello_encode(const udssc_hello_t *m, uint8_t *buf) {
    buf[0] = (uint8_t)m->protocol_version;
    buf[1] = (uint8_t)m->fw_major;
    buf[2] = (uint8_t)m->fw_minor;
    buf[3] = (uint8_t)m->fw_patch;
    udssc_put_u32(buf + 4, (uint32_t)m->build_id);
    buf[8] = (uint8_t)m->reset_cause;
    return 9u;
}
static inline void udssc_hello_decode(const uint8_t *buf, udssc_hello_t *m) {
    m->protocol_version = (uint8_t)buf[0];
    m->fw_major = (uint8_t)buf[1];
    m->fw_minor = (uint8_t)buf[2];
    m->fw_patch = (uint8_t)buf[3];
    m->build_id = (uint32_t)udssc_get_u32(buf + 4);
    m->reset_cause = (uint8_t)buf[8];
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_hello_check_range(const udssc_hello_t *m) {
    (void)m;
    return 0u;
}

/* telemetry (0x82, fw_to_host): Periodic state at telemetry_hz. */
#define UDSSC_MSG_TELEMETRY 0x82u
#define UDSSC_LEN_TELEMETRY 45u
#define UDSSC_ACK_TELEMETRY 0u
#define UDSSC_TELEMETRY_FW_TIME_MS_MIN 0UL  /* [ms] x1 */
#define UDSSC_TELEMETRY_FW_TIME_MS_MAX 4294967295UL
#define UDSSC_TELEMETRY_ENC_LEFT_MIN (-2147483647L - 1)  /* [counts] x1 */
#define UDSSC_TELEMETRY_ENC_LEFT_MAX 2147483647L
#define UDSSC_TELEMETRY_ENC_RIGHT_MIN (-2147483647L - 1)  /* [counts] x1 */
#define UDSSC_TELEMETRY_ENC_RIGHT_MAX 2147483647L
#define UDSSC_TELEMETRY_SPEED_LEFT_MMPS_MIN -32768  /* [mm/s] x1 */
#define UDSSC_TELEMETRY_SPEED_LEFT_MMPS_MAX 32767
#define UDSSC_TELEMETRY_SPEED_RIGHT_MMPS_MIN -32768  /* [mm/s] x1 */
#define UDSSC_TELEMETRY_SPEED_RIGHT_MMPS_MAX 32767
#define UDSSC_TELEMETRY_TARGET_LEFT_MMPS_MIN -800  /* [mm/s] x1 */
#define UDSSC_TELEMETRY_TARGET_LEFT_MMPS_MAX 800
#define UDSSC_TELEMETRY_TARGET_RIGHT_MMPS_MIN -800  /* [mm/s] x1 */
#define UDSSC_TELEMETRY_TARGET_RIGHT_MMPS_MAX 800
#define UDSSC_TELEMETRY_PWM_LEFT_MIN -400  /* [duty (of 400)] x1 */
#define UDSSC_TELEMETRY_PWM_LEFT_MAX 400
#define UDSSC_TELEMETRY_PWM_RIGHT_MIN -400  /* [duty (of 400)] x1 */
#define UDSSC_TELEMETRY_PWM_RIGHT_MAX 400
#define UDSSC_TELEMETRY_BATTERY_MV_MIN 0  /* [mV] x1 */
#define UDSSC_TELEMETRY_BATTERY_MV_MAX 65535
#define UDSSC_TELEMETRY_STATUS_FLAGS_MIN 0  /* [bits] x1 */
#define UDSSC_TELEMETRY_STATUS_FLAGS_MAX 65535
#define UDSSC_TELEMETRY_LAST_CMD_SEQ_MIN 0  /* [] x1 */
#define UDSSC_TELEMETRY_LAST_CMD_SEQ_MAX 255
#define UDSSC_TELEMETRY_ERR_CRC_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_CRC_MAX 65535
#define UDSSC_TELEMETRY_ERR_FRAMING_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_FRAMING_MAX 65535
#define UDSSC_TELEMETRY_ERR_LENGTH_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_LENGTH_MAX 65535
#define UDSSC_TELEMETRY_ERR_VERSION_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_VERSION_MAX 65535
#define UDSSC_TELEMETRY_ERR_UNKNOWN_TYPE_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_UNKNOWN_TYPE_MAX 65535
#define UDSSC_TELEMETRY_ERR_RANGE_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_RANGE_MAX 65535
#define UDSSC_TELEMETRY_ERR_ENCODER_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_ERR_ENCODER_MAX 65535
#define UDSSC_TELEMETRY_WATCHDOG_TRIPS_MIN 0  /* [count] x1 */
#define UDSSC_TELEMETRY_WATCHDOG_TRIPS_MAX 65535
typedef struct {
    uint32_t fw_time_ms;  /* [ms] */
    int32_t enc_left;  /* [counts] */
    int32_t enc_right;  /* [counts] */
    int16_t speed_left_mmps;  /* [mm/s] */
    int16_t speed_right_mmps;  /* [mm/s] */
    int16_t target_left_mmps;  /* [mm/s] */
    int16_t target_right_mmps;  /* [mm/s] */
    int16_t pwm_left;  /* [duty (of 400)] */
    int16_t pwm_right;  /* [duty (of 400)] */
    uint16_t battery_mv;  /* [mV] */
    uint16_t status_flags;  /* [bits] */
    uint8_t last_cmd_seq;  /* [] */
    uint16_t err_crc;  /* [count] */
    uint16_t err_framing;  /* [count] */
    uint16_t err_length;  /* [count] */
    uint16_t err_version;  /* [count] */
    uint16_t err_unknown_type;  /* [count] */
    uint16_t err_range;  /* [count] */
    uint16_t err_encoder;  /* [count] */
    uint16_t watchdog_trips;  /* [count] */
} udssc_telemetry_t;
static inline uint8_t udssc_telemetry_encode(const udssc_telemetry_t *m, uint8_t *buf) {
    udssc_put_u32(buf + 0, (uint32_t)m->fw_time_ms);
    udssc_put_u32(buf + 4, (uint32_t)m->enc_left);
    udssc_put_u32(buf + 8, (uint32_t)m->enc_right);
    udssc_put_u16(buf + 12, (uint16_t)m->speed_left_mmps);
    udssc_put_u16(buf + 14, (uint16_t)m->speed_right_mmps);
    udssc_put_u16(buf + 16, (uint16_t)m->target_left_mmps);
    udssc_put_u16(buf + 18, (uint16_t)m->target_right_mmps);
    udssc_put_u16(buf + 20, (uint16_t)m->pwm_left);
    udssc_put_u16(buf + 22, (uint16_t)m->pwm_right);
    udssc_put_u16(buf + 24, (uint16_t)m->battery_mv);
    udssc_put_u16(buf + 26, (uint16_t)m->status_flags);
    buf[28] = (uint8_t)m->last_cmd_seq;
    udssc_put_u16(buf + 29, (uint16_t)m->err_crc);
    udssc_put_u16(buf + 31, (uint16_t)m->err_framing);
    udssc_put_u16(buf + 33, (uint16_t)m->err_length);
    udssc_put_u16(buf + 35, (uint16_t)m->err_version);
    udssc_put_u16(buf + 37, (uint16_t)m->err_unknown_type);
    udssc_put_u16(buf + 39, (uint16_t)m->err_range);
    udssc_put_u16(buf + 41, (uint16_t)m->err_encoder);
    udssc_put_u16(buf + 43, (uint16_t)m->watchdog_trips);
    return 45u;
}
static inline void udssc_telemetry_decode(const uint8_t *buf, udssc_telemetry_t *m) {
    m->fw_time_ms = (uint32_t)udssc_get_u32(buf + 0);
    m->enc_left = (int32_t)udssc_get_u32(buf + 4);
    m->enc_right = (int32_t)udssc_get_u32(buf + 8);
    m->speed_left_mmps = (int16_t)udssc_get_u16(buf + 12);
    m->speed_right_mmps = (int16_t)udssc_get_u16(buf + 14);
    m->target_left_mmps = (int16_t)udssc_get_u16(buf + 16);
    m->target_right_mmps = (int16_t)udssc_get_u16(buf + 18);
    m->pwm_left = (int16_t)udssc_get_u16(buf + 20);
    m->pwm_right = (int16_t)udssc_get_u16(buf + 22);
    m->battery_mv = (uint16_t)udssc_get_u16(buf + 24);
    m->status_flags = (uint16_t)udssc_get_u16(buf + 26);
    m->last_cmd_seq = (uint8_t)buf[28];
    m->err_crc = (uint16_t)udssc_get_u16(buf + 29);
    m->err_framing = (uint16_t)udssc_get_u16(buf + 31);
    m->err_length = (uint16_t)udssc_get_u16(buf + 33);
    m->err_version = (uint16_t)udssc_get_u16(buf + 35);
    m->err_unknown_type = (uint16_t)udssc_get_u16(buf + 37);
    m->err_range = (uint16_t)udssc_get_u16(buf + 39);
    m->err_encoder = (uint16_t)udssc_get_u16(buf + 41);
    m->watchdog_trips = (uint16_t)udssc_get_u16(buf + 43);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_telemetry_check_range(const udssc_telemetry_t *m) {
    if (m->target_left_mmps < UDSSC_TELEMETRY_TARGET_LEFT_MMPS_MIN || m->target_left_mmps > UDSSC_TELEMETRY_TARGET_LEFT_MMPS_MAX) return 6u;
    if (m->target_right_mmps < UDSSC_TELEMETRY_TARGET_RIGHT_MMPS_MIN || m->target_right_mmps > UDSSC_TELEMETRY_TARGET_RIGHT_MMPS_MAX) return 7u;
    if (m->pwm_left < UDSSC_TELEMETRY_PWM_LEFT_MIN || m->pwm_left > UDSSC_TELEMETRY_PWM_LEFT_MAX) return 8u;
    if (m->pwm_right < UDSSC_TELEMETRY_PWM_RIGHT_MIN || m->pwm_right > UDSSC_TELEMETRY_PWM_RIGHT_MAX) return 9u;
    return 0u;
}

/* ack (0x83, fw_to_host): A command with ack = true was accepted. */
#define UDSSC_MSG_ACK 0x83u
#define UDSSC_LEN_ACK 2u
#define UDSSC_ACK_ACK 0u
#define UDSSC_ACK_ACKED_SEQ_MIN 0  /* [] x1 */
#define UDSSC_ACK_ACKED_SEQ_MAX 255
#define UDSSC_ACK_ACKED_TYPE_MIN 0  /* [] x1 */
#define UDSSC_ACK_ACKED_TYPE_MAX 255
typedef struct {
    uint8_t acked_seq;  /* [] */
    uint8_t acked_type;  /* [] */
} udssc_ack_t;
static inline uint8_t udssc_ack_encode(const udssc_ack_t *m, uint8_t *buf) {
    buf[0] = (uint8_t)m->acked_seq;
    buf[1] = (uint8_t)m->acked_type;
    return 2u;
}
static inline void udssc_ack_decode(const uint8_t *buf, udssc_ack_t *m) {
    m->acked_seq = (uint8_t)buf[0];
    m->acked_type = (uint8_t)buf[1];
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_ack_check_range(const udssc_ack_t *m) {
    (void)m;
    return 0u;
}

/* nack (0x84, fw_to_host): A command was refused and changed nothing; reason from [nack_reasons]. */
#define UDSSC_MSG_NACK 0x84u
#define UDSSC_LEN_NACK 4u
#define UDSSC_ACK_NACK 0u
#define UDSSC_NACK_NACKED_SEQ_MIN 0  /* [] x1 */
#define UDSSC_NACK_NACKED_SEQ_MAX 255
#define UDSSC_NACK_NACKED_TYPE_MIN 0  /* [] x1 */
#define UDSSC_NACK_NACKED_TYPE_MAX 255
#define UDSSC_NACK_REASON_MIN 1  /* [] x1 */
#define UDSSC_NACK_REASON_MAX 4
#define UDSSC_NACK_FIELD_INDEX_MIN 0  /* [] x1 */
#define UDSSC_NACK_FIELD_INDEX_MAX 255
typedef struct {
    uint8_t nacked_seq;  /* [] */
    uint8_t nacked_type;  /* [] */
    uint8_t reason;  /* [] */
    uint8_t field_index;  /* [] */
} udssc_nack_t;
static inline uint8_t udssc_nack_encode(const udssc_nack_t *m, uint8_t *buf) {
    buf[0] = (uint8_t)m->nacked_seq;
    buf[1] = (uint8_t)m->nacked_type;
    buf[2] = (uint8_t)m->reason;
    buf[3] = (uint8_t)m->field_index;
    return 4u;
}
static inline void udssc_nack_decode(const uint8_t *buf, udssc_nack_t *m) {
    m->nacked_seq = (uint8_t)buf[0];
    m->nacked_type = (uint8_t)buf[1];
    m->reason = (uint8_t)buf[2];
    m->field_index = (uint8_t)buf[3];
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_nack_check_range(const udssc_nack_t *m) {
    if (m->reason < UDSSC_NACK_REASON_MIN || m->reason > UDSSC_NACK_REASON_MAX) return 3u;
    return 0u;
}

/* pong (0x85, fw_to_host): Answer to ping. */
#define UDSSC_MSG_PONG 0x85u
#define UDSSC_LEN_PONG 8u
#define UDSSC_ACK_PONG 0u
#define UDSSC_PONG_TOKEN_MIN 0UL  /* [] x1 */
#define UDSSC_PONG_TOKEN_MAX 4294967295UL
#define UDSSC_PONG_FW_TIME_MS_MIN 0UL  /* [ms] x1 */
#define UDSSC_PONG_FW_TIME_MS_MAX 4294967295UL
typedef struct {
    uint32_t token;  /* [] */
    uint32_t fw_time_ms;  /* [ms] */
} udssc_pong_t;
static inline uint8_t udssc_pong_encode(const udssc_pong_t *m, uint8_t *buf) {
    udssc_put_u32(buf + 0, (uint32_t)m->token);
    udssc_put_u32(buf + 4, (uint32_t)m->fw_time_ms);
    return 8u;
}
static inline void udssc_pong_decode(const uint8_t *buf, udssc_pong_t *m) {
    m->token = (uint32_t)udssc_get_u32(buf + 0);
    m->fw_time_ms = (uint32_t)udssc_get_u32(buf + 4);
}
/* 0 when every field is in range, else 1 + the index of the first offending field */
static inline uint8_t udssc_pong_check_range(const udssc_pong_t *m) {
    (void)m;
    return 0u;
}

#endif /* UDSSC_PROTO_H */
