/*
 * The application: boots the HAL, then feeds HAL samples into the pure core in one loop.
 *
 *   every pass:  pet the watchdog; received bytes -> core; for every 2 kHz tick counted by the
 *                Timer3 ISR since the last pass: encoder totals + battery -> zumo_core_tick();
 *                poll the ADC; core transmit bytes -> UART ring; core duty -> Timer1;
 *                once the bootloader was requested and its ack has left: reset into it.
 * Nothing here waits. A pass is far shorter than a tick, so ticks are handled as they come;
 * if a pass ever takes longer, the missed ticks are run back to back (the first with the
 * whole encoder delta), so time and the encoder sums stay right.
 */
#include <avr/interrupt.h>
#include <stdint.h>

#include "hal_adc.h"
#include "hal_encoders.h"
#include "hal_motors.h"
#include "hal_tick.h"
#include "hal_wdt.h"
#include "transport.h"
#include "zumo_core.h"
#include "zumo_core_state.h" /* sizeof(zumo_core_t) for the static instance */

#ifndef UDSSC_BUILD_ID
#define UDSSC_BUILD_ID 0 /* the Makefile passes the short git hash */
#endif

static zumo_core_t core;

static void pump_tx(void)
{
    uint8_t buf[16];
    uint8_t room = transport_tx_free();
    while (room > 0) {
        uint8_t n = (uint8_t)zumo_core_tx_pop(&core, buf, room < sizeof buf ? room : sizeof buf);
        if (n == 0) {
            return;
        }
        for (uint8_t i = 0; i < n; i++) {
            transport_tx(buf[i]);
        }
        room = (uint8_t)(room - n);
    }
}

int main(void)
{
    uint8_t cause = hal_wdt_reset_cause();
    hal_motors_init();
    hal_encoders_init();
    hal_adc_init();
    transport_init();
    hal_tick_init();
    zumo_core_init(&core, cause, (uint32_t)UDSSC_BUILD_ID);
    hal_wdt_init();

    hal_tick_sample_t s;
    hal_tick_sample(&s);
    uint8_t ticks_done = s.count;
    uint16_t last_left = s.left;
    uint16_t last_right = s.right;
    int32_t total_left = 0;
    int32_t total_right = 0;
    sei();

    for (;;) {
        hal_wdt_pet();

        uint8_t byte;
        while (transport_rx(&byte)) {
            zumo_core_rx_byte(&core, byte);
            if (byte == 0) {
                pump_tx(); /* a frame ended: move its reply out before the next one queues */
            }
        }
        if (transport_take_overflow()) {
            zumo_core_note_rx_overflow(&core);
        }

        hal_tick_sample(&s);
        while (ticks_done != s.count) {
            /* int16 ISR counts -> int32 totals; uint16 difference handles the wrap */
            total_left += (int16_t)(uint16_t)(s.left - last_left);
            total_right += (int16_t)(uint16_t)(s.right - last_right);
            last_left = s.left;
            last_right = s.right;
            zumo_core_tick(&core, total_left, total_right, hal_adc_battery_mv(), s.errors);
            ticks_done++;
        }
        hal_adc_poll();
        pump_tx();

        int16_t left, right;
        zumo_core_pwm(&core, &left, &right);
        hal_motors_set(left, right);

        /* pump_tx() moved everything it could; the ack is out once both queues are empty
         * (the last byte or two still shift out during the 120 ms before the reset) */
        if (zumo_core_bootloader_requested(&core) && zumo_core_tx_pending(&core) == 0 && transport_tx_empty()) {
            hal_motors_set(0, 0);
            hal_wdt_enter_bootloader();
        }
    }
}
