/*
 * hal_wdt: the AVR hardware watchdog (reset mode, no interrupt) and the reset into the
 * Caterina bootloader. The main loop pets it for every 2 kHz tick it runs, so a hung loop or a
 * dead tick resets the firmware after 250 ms.
 * MCUSR is saved and cleared in .init3 (before main), as a watchdog reset leaves the watchdog
 * running at its shortest timeout.
 */
#ifndef HAL_WDT_H
#define HAL_WDT_H

#include <stdint.h>

/* MCUSR at boot (PORF 1, EXTRF 2, BORF 4, WDRF 8) */
uint8_t hal_wdt_reset_cause(void);
void hal_wdt_init(void);
void hal_wdt_pet(void);
/* writes the key 0x7777 at 0x0800 and at RAMEND-1 (old and new Caterina), then waits with
 * interrupts off for the 120 ms watchdog reset */
void hal_wdt_enter_bootloader(void) __attribute__((noreturn));

#endif /* HAL_WDT_H */
