/*
 * libzumo_emu: the firmware emulator's inner loop in C, so a Python process can run dozens of
 * cars: one call runs N 0.5 ms ticks of  UART bytes -> zumo_core -> PWM -> motor_model -> encoder
 * totals -> zumo_core_tick.  The firmware core itself is NOT compiled in: the caller (ctypes, in
 * sim_harness.firmware) loads firmware_zumo/build/host/libzumo_core.so and hands its function
 * pointers to emu_new(), so the emulator always runs exactly the logic the firmware runs.
 *
 * Bytes move at the 250 000 baud line rate (12.5 bytes per tick in each direction).  An accepted
 * enter_bootloader is modelled like the AVR app: once the ack has left, the key counts as written
 * and EMU_WDT_TICKS later the core restarts with reset cause WDRF.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "motor_model.h"
#include "world.h"

#define EMU_TICK_S 0.0005
#define EMU_BYTES_PER_TICK_X2 25u /* 250 000 baud / 10 bits / 2000 Hz = 12.5 bytes */
#define EMU_WDT_TICKS 240u        /* hal_wdt_enter_bootloader: WDTO_120MS after the key write */
#define EMU_RING 65536u
#define WDRF 0x08u
#define PORF 0x01u

typedef struct {
    uint16_t (*state_size)(void);
    void (*init)(void *z, uint8_t reset_cause, uint32_t build_id);
    void (*rx_byte)(void *z, uint8_t byte);
    void (*note_rx_overflow)(void *z);
    void (*tick)(void *z, int32_t enc_left_total, int32_t enc_right_total, uint16_t battery_mv,
                 uint16_t encoder_errors);
    uint16_t (*tx_pop)(void *z, uint8_t *out, uint16_t max);
    void (*pwm)(const void *z, int16_t *left, int16_t *right);
    uint8_t (*bootloader_requested)(const void *z);
    uint32_t (*time_ms)(const void *z);
} emu_core_api_t;

typedef struct {
    emu_core_api_t api;
    void *core;
    uint32_t build_id;
    motor_params_t mp[2];
    motor_state_t ms[2];
    int16_t pwm[2];
    double battery_mv;
    uint8_t rx[EMU_RING];
    uint32_t rx_head, rx_tail;
    uint32_t rx_credit_x2, tx_credit_x2;
    uint64_t ticks, rx_fed, tx_bytes;
    uint32_t resets, wdt_resets, key_writes;
    uint32_t wdt_countdown;
} emu_t;

/* ground truth layout shared with sim_harness.firmware (doubles) */
enum {
    GT_T_S, GT_ANGLE_L, GT_ANGLE_R, GT_SPEED_L, GT_SPEED_R, GT_PWM_L, GT_PWM_R, GT_COUNT_L, GT_COUNT_R,
    GT_RX_FED, GT_TX_BYTES, GT_RESETS, GT_WDT_RESETS, GT_KEY_WRITES, GT_BATTERY_MV, GT_N
};

static uint16_t adc_battery_mv(double mv) {
    /* what the AVR app reports: ADC6 of V/2 against 5 V AVCC, V = 2 * raw * 5000 / 1024 */
    long raw = (long)(mv / 2.0 * 1024.0 / 5000.0); /* the ADC truncates */
    if (raw > 1023) raw = 1023;
    if (raw < 0) raw = 0;
    return (uint16_t)(2 * raw * 5000 / 1024);
}

static void emu_boot(emu_t *e, uint8_t cause) {
    e->api.init(e->core, cause, e->build_id);
    e->pwm[0] = e->pwm[1] = 0;
    e->wdt_countdown = 0;
}

emu_t *emu_new(const emu_core_api_t *api, const motor_params_t *left, const motor_params_t *right, double battery_mv,
               uint32_t build_id) {
    emu_t *e = calloc(1, sizeof *e);
    if (!e) return NULL;
    e->api = *api;
    e->core = calloc(1, api->state_size());
    if (!e->core) {
        free(e);
        return NULL;
    }
    e->build_id = build_id;
    e->mp[0] = *left;
    e->mp[1] = *right;
    motor_init(&e->ms[0]);
    motor_init(&e->ms[1]);
    e->battery_mv = battery_mv;
    emu_boot(e, PORF);
    return e;
}

void emu_free(emu_t *e) {
    if (!e) return;
    free(e->core);
    free(e);
}

void emu_set_battery(emu_t *e, double mv) { e->battery_mv = mv; }

/* queue bytes from the host; returns how many fitted */
uint32_t emu_feed(emu_t *e, const uint8_t *data, uint32_t n) {
    uint32_t i = 0;
    for (; i < n; i++) {
        uint32_t next = (e->rx_head + 1) % EMU_RING;
        if (next == e->rx_tail) break;
        e->rx[e->rx_head] = data[i];
        e->rx_head = next;
    }
    return i;
}

/* run n ticks; the firmware's output goes to tx (at most tx_max bytes: the line rate bounds it
 * by 13 * n + 1); returns the number of bytes written to tx */
uint32_t emu_step(emu_t *e, uint32_t n, uint8_t *tx, uint32_t tx_max) {
    uint32_t out = 0;
    for (uint32_t t = 0; t < n; t++) {
        e->rx_credit_x2 += EMU_BYTES_PER_TICK_X2;
        while (e->rx_credit_x2 >= 2 && e->rx_tail != e->rx_head) {
            e->api.rx_byte(e->core, e->rx[e->rx_tail]);
            e->rx_tail = (e->rx_tail + 1) % EMU_RING;
            e->rx_credit_x2 -= 2;
            e->rx_fed++;
        }
        if (e->rx_tail == e->rx_head) e->rx_credit_x2 &= 1u; /* an idle line saves no credit */
        for (int w = 0; w < 2; w++) motor_step(&e->mp[w], &e->ms[w], e->pwm[w], e->battery_mv, EMU_TICK_S);
        e->api.tick(e->core, e->ms[0].count, e->ms[1].count, adc_battery_mv(e->battery_mv), 0);
        e->ticks++;
        e->tx_credit_x2 += EMU_BYTES_PER_TICK_X2;
        uint16_t room = (uint16_t)(e->tx_credit_x2 / 2);
        if (room > tx_max - out) room = (uint16_t)(tx_max - out);
        uint16_t got = room ? e->api.tx_pop(e->core, tx + out, room) : 0;
        out += got;
        e->tx_bytes += got;
        e->tx_credit_x2 = got < room ? (e->tx_credit_x2 & 1u) : e->tx_credit_x2 - 2u * got;
        e->api.pwm(e->core, &e->pwm[0], &e->pwm[1]);
        if (e->wdt_countdown) {
            if (--e->wdt_countdown == 0) {
                e->resets++;
                e->wdt_resets++;
                emu_boot(e, WDRF);
            }
        } else if (e->api.bootloader_requested(e->core) && got < room) {
            /* the ack has left (nothing more to send): the app writes the key, the watchdog bites */
            e->key_writes++;
            e->wdt_countdown = EMU_WDT_TICKS;
        }
    }
    return out;
}

void emu_ground_truth(const emu_t *e, double *gt) {
    gt[GT_T_S] = (double)e->ticks * EMU_TICK_S;
    gt[GT_ANGLE_L] = e->ms[0].angle_rad;
    gt[GT_ANGLE_R] = e->ms[1].angle_rad;
    gt[GT_SPEED_L] = e->ms[0].speed_mps;
    gt[GT_SPEED_R] = e->ms[1].speed_mps;
    gt[GT_PWM_L] = e->pwm[0];
    gt[GT_PWM_R] = e->pwm[1];
    gt[GT_COUNT_L] = e->ms[0].count;
    gt[GT_COUNT_R] = e->ms[1].count;
    gt[GT_RX_FED] = (double)e->rx_fed;
    gt[GT_TX_BYTES] = (double)e->tx_bytes;
    gt[GT_RESETS] = e->resets;
    gt[GT_WDT_RESETS] = e->wdt_resets;
    gt[GT_KEY_WRITES] = e->key_writes;
    gt[GT_BATTERY_MV] = e->battery_mv;
}

uint32_t emu_ground_truth_len(void) { return GT_N; }

/* A fleet's substep in one call (the in-process engine): run n ticks of each of `count`
 * emulators; emulator i appends its output to tx + i * tx_stride at offset tx_len[i] (the caller
 * empties it), and writes its wheel surface speeds and PWM to wheels[4 i .. 4 i + 3]. */
void emu_step_fleet(emu_t **es, uint32_t count, uint32_t n, uint8_t *tx, uint32_t tx_stride, uint32_t *tx_len,
                    double *wheels) {
    for (uint32_t i = 0; i < count; i++) {
        emu_t *e = es[i];
        uint32_t used = tx_len[i];
        tx_len[i] = used + emu_step(e, n, tx + (size_t)i * tx_stride + used, tx_stride - used);
        wheels[4 * i + 0] = e->ms[0].speed_mps;
        wheels[4 * i + 1] = e->ms[1].speed_mps;
        wheels[4 * i + 2] = e->pwm[0];
        wheels[4 * i + 3] = e->pwm[1];
    }
}

/* `substeps` fleet substeps of n ticks each in one call (one call per control step instead of one
 * per 1 ms substep): exactly emu_step_fleet repeated, the wheels after substep k written to
 * wheels[4 * (count * k + i) .. + 3]. The firmware does not read the bodies, so its part of a
 * step does not wait for the world's integration. */
void emu_step_fleet_substeps(emu_t **es, uint32_t count, uint32_t n, uint32_t substeps, uint8_t *tx,
                             uint32_t tx_stride, uint32_t *tx_len, double *wheels) {
    for (uint32_t k = 0; k < substeps; k++) {
        emu_step_fleet(es, count, n, tx, tx_stride, tx_len, wheels + (size_t)4 * count * k);
    }
}

/* Queue each emulator's host bytes in one call (the in-process engine's links write in memory):
 * emulator i gets rx_len[i] bytes, taken from rx one car after the other.  Returns 0, or i + 1
 * for the first emulator whose receive queue overflowed (the rest are then not fed). */
uint32_t emu_feed_fleet(emu_t **es, uint32_t count, const uint8_t *rx, const uint32_t *rx_len) {
    size_t at = 0;
    for (uint32_t i = 0; i < count; i++) {
        if (rx_len[i] && emu_feed(es[i], rx + at, rx_len[i]) != rx_len[i]) return i + 1;
        at += rx_len[i];
    }
    return 0;
}

/* A control step of the whole world in one call: `substeps` fleet substeps of n ticks (exactly
 * emu_step_fleet_substeps, the wheels after substep k in wheels[4 (count k + i) ..]), each body
 * integrated and each battery drained after every substep (world.c), the pose after substep k in
 * poses[3 (count k + i) ..] (x, y, yaw: what the motion capture samples), and at the end each
 * firmware's battery ADC set to its battery's terminal voltage.  state[WB_N i ..] is car i's body
 * and battery (world.h), read and written.  A body whose heading leaves [-pi, pi] during the step
 * keeps its pose, v, omega and odometer of the start, and wrapped[i] is set: the caller integrates
 * its step with world.py's wrap (its battery is drained here all the same).  Returns how many
 * bodies were left to the caller. */
uint32_t emu_step_world(emu_t **es, uint32_t count, uint32_t n, uint32_t substeps, uint8_t *tx, uint32_t tx_stride,
                        uint32_t *tx_len, const world_params_t *p, double *state, double *wheels, double *poses,
                        uint8_t *wrapped) {
    emu_step_fleet_substeps(es, count, n, substeps, tx, tx_stride, tx_len, wheels);
    uint32_t left = 0;
    for (uint32_t i = 0; i < count; i++) {
        double *b = state + (size_t)WB_N * i;
        double start[WB_N];
        memcpy(start, b, sizeof start);
        double s0 = sin(b[WB_YAW]), c0 = cos(b[WB_YAW]);
        wrapped[i] = 0;
        for (uint32_t k = 0; k < substeps; k++) {
            const double *wh = wheels + (size_t)4 * (count * k + i);
            double current = world_battery_current_a(p, wh[2], wh[3], wh[0], wh[1]);
            b[WB_DRAWN_MAH] += current * p->substep_s / 3.6;
            b[WB_CURRENT_A] = current;
            if (!wrapped[i] && world_body_substep(p, b, wh[0], wh[1], &s0, &c0)) {
                wrapped[i] = 1;
                memcpy(b, start, (size_t)WB_DRAWN_MAH * sizeof(double)); /* the pose part only */
                left++;
            }
            double *pose = poses + (size_t)3 * (count * k + i);
            pose[0] = b[WB_X];
            pose[1] = b[WB_Y];
            pose[2] = b[WB_YAW];
        }
        emu_set_battery(es[i], world_battery_voltage_mv(p, b[WB_DRAWN_MAH], b[WB_CURRENT_A]));
    }
    return left;
}
