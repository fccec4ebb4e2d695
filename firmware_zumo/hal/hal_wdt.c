#include "hal_wdt.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#define CATERINA_KEY 0x7777u
#define CATERINA_KEY_OLD_ADDR 0x0800u

static uint8_t mcusr_at_boot __attribute__((section(".noinit")));

void hal_wdt_early(void) __attribute__((naked, used, section(".init3")));
void hal_wdt_early(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

uint8_t hal_wdt_reset_cause(void)
{
    return mcusr_at_boot;
}

void hal_wdt_init(void)
{
    wdt_enable(WDTO_250MS);
}

void hal_wdt_pet(void)
{
    wdt_reset();
}

void hal_wdt_enter_bootloader(void)
{
    cli();
    /* the stack is dead from here on: nothing returns, so RAMEND-1 may be overwritten */
    *(volatile uint16_t *)CATERINA_KEY_OLD_ADDR = CATERINA_KEY;
    *(volatile uint16_t *)(RAMEND - 1) = CATERINA_KEY;
    wdt_enable(WDTO_120MS);
    wdt_reset(); /* restart the count, so the reset comes 120 ms from now, not from the last pet */
    for (;;) {
    }
}
