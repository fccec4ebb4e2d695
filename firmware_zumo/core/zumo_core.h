/*
 * zumo_core: the whole firmware logic with no hardware access -- the contract between the
 * AVR application (app/, hal/) and everything that runs the same logic on a host: the host
 * unit tests, and the firmware emulator in sim_harness (which loads it with ctypes).
 *
 * Time comes in as 2 kHz ticks; encoder counts come in as running totals sampled at each tick;
 * bytes come in from and go out to a byte transport. No <avr/...>, no volatile, no globals.
 *
 * The AVR app calls, in its main loop:
 *   zumo_core_rx_byte() for every byte its USART1 receive ring holds,
 *   zumo_core_tick() once per Timer3 tick (with the totals the ISR sampled),
 *   zumo_core_tx_pop() to move outgoing bytes into its transmit ring,
 *   zumo_core_pwm() to write OCR1A/OCR1B and the direction pins (after every tick and after
 *     every received frame: an accepted set_wheel_speeds changes the duty at once),
 *   zumo_core_bootloader_requested() to write the Caterina key and let the watchdog reset.
 */
#ifndef ZUMO_CORE_H
#define ZUMO_CORE_H

#include <stdint.h>

#include "udssc_proto.h"
#include "zumo_hw.h" /* ZUMO_TICK_HZ */

typedef struct zumo_core zumo_core_t; /* full definition in zumo_core_state.h */

/* size of zumo_core_t in bytes, so a host (ctypes) can allocate one */
uint16_t zumo_core_state_size(void);

/* reset_cause: the MCUSR bits at boot; queues the hello frame */
void zumo_core_init(zumo_core_t *z, uint8_t reset_cause, uint32_t build_id);

/* one received byte from the transport (0x00 ends a frame) */
void zumo_core_rx_byte(zumo_core_t *z, uint8_t byte);

/* tell the core the receive ring overflowed (sets STATUS_RX_OVERFLOW) */
void zumo_core_note_rx_overflow(zumo_core_t *z);

/* one 0.5 ms tick: the encoder totals sampled at this tick, the battery voltage, and the
 * count of quadrature decode errors so far (from the encoder ISRs) */
void zumo_core_tick(zumo_core_t *z, int32_t enc_left_total, int32_t enc_right_total, uint16_t battery_mv,
                    uint16_t encoder_errors);

/* take up to max pending transmit bytes; returns how many were copied */
uint16_t zumo_core_tx_pop(zumo_core_t *z, uint8_t *out, uint16_t max);

/* bytes still waiting in the core's transmit queue (added to the fixed API) */
uint16_t zumo_core_tx_pending(const zumo_core_t *z);

/* current PWM duty, -400..400 (sign = direction); changes on control periods, on the watchdog,
 * and when a command changes a target (set_wheel_speeds applies its feed-forward at once) */
void zumo_core_pwm(const zumo_core_t *z, int16_t *left, int16_t *right);

/* the 1200-baud touch of the USB link (no command, so no ack): motors to 0, targets held there,
 * as after an accepted enter_bootloader */
void zumo_core_enter_bootloader(zumo_core_t *z);

/* nonzero once an enter_bootloader command was accepted (and its ack queued) or after
 * zumo_core_enter_bootloader() */
uint8_t zumo_core_bootloader_requested(const zumo_core_t *z);

/* firmware time in ms (ticks / 2) */
uint32_t zumo_core_time_ms(const zumo_core_t *z);

#endif /* ZUMO_CORE_H */
