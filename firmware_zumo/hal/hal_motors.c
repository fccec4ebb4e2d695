#include "hal_motors.h"

#include "pins.h"

static int16_t last_left, last_right;

void hal_motors_init(void)
{
    pins_motors_init();
    last_left = 0;
    last_right = 0;
}

static uint16_t magnitude(int16_t duty)
{
    uint16_t m = (uint16_t)(duty < 0 ? -duty : duty);
    return m > ZUMO_DUTY_MAX ? ZUMO_DUTY_MAX : m;
}

void hal_motors_set(int16_t left, int16_t right)
{
    if (left != last_left) {
        if ((left < 0) != (last_left < 0)) {
            if (left < 0) {
                PORTB |= (1 << PIN_MOTOR_L_DIR);
            } else {
                PORTB &= (uint8_t)~(1 << PIN_MOTOR_L_DIR);
            }
        }
        OCR1B = magnitude(left); /* avr-gcc writes the high byte (TEMP) first */
        last_left = left;
    }
    if (right != last_right) {
        if ((right < 0) != (last_right < 0)) {
            if (right < 0) {
                PORTB |= (1 << PIN_MOTOR_R_DIR);
            } else {
                PORTB &= (uint8_t)~(1 << PIN_MOTOR_R_DIR);
            }
        }
        OCR1A = magnitude(right);
        last_right = right;
    }
}
