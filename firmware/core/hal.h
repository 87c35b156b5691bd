/* What the portable core asks of a target: one implementation per board (firmware/avr/) and one
 * in the host test runner (firmware/test/). The core never touches a register of the chip. */
#ifndef HAL_H
#define HAL_H

#include <stdint.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
#define FLASH PROGMEM
#define flash_byte(p) pgm_read_byte(p)
#define flash_word(p) pgm_read_word(p)
#define flash_dword(p) pgm_read_dword(p)
#else
#define FLASH
#define flash_byte(p) (*(const uint8_t *)(p))
#define flash_word(p) (*(const uint16_t *)(p))
#define flash_dword(p) (*(const uint32_t *)(p))
#endif

/* Outputs. A pulse is in 1/16 µs; 0 means "no pulses at all" (torque off). The target rounds it
 * to what its hardware can do and applies it from the next PWM period on. */
uint8_t hal_channel_count(void);
uint32_t hal_frame_us(void); /* the PWM period: the motion model steps once per period */
void hal_pwm(uint8_t channel, uint16_t pulse_x16);
uint8_t hal_output_fault(uint8_t channel); /* nonzero when the output stage does not answer */

/* The serial port to the host. */
void hal_put(uint8_t byte);      /* queue one byte (waits while the queue is full) */
void hal_flush(void);            /* wait until every queued byte has left the UART */
void hal_set_baud(uint8_t code); /* Baud Rate register value (0 9600 .. 4 2 Mbps) */
void hal_delay_2us(uint8_t n);   /* busy-wait n × 2 µs (Return Delay Time) */
/* Before each answer the protocol sends: the target finishes a motion step that is due, and moves
 * its widths to the outputs, first. Answers cost as much CPU as their wire time (a SYNC READ of
 * seven channels' state, 3 ms), so a step left waiting behind them missed its period's pulse. */
void hal_service(void);
uint32_t hal_ms(void);           /* milliseconds since reset */
/* The board clock, µs, from the PWM period's own timer: now, and when the period under way began
 * (its pulses rose then). Both wrap at 2^32 µs; period starts are hal_frame_us() apart. */
void hal_clock(uint32_t *now_us, uint32_t *period_start_us);

/* Standalone shows (show.h): the flash area a show is written to (bytes at an offset, and how many
 * it holds; 0: the target has none), the trigger input (1 while it is active: pulled low), and the
 * cue output for the show's sound player (1 from the sound's start to the show's end). */
uint8_t hal_show_byte(uint32_t offset);
uint32_t hal_show_size(void);
uint8_t hal_trigger(void);
void hal_show_cue(uint8_t on);

/* Settings memory (EEPROM on the AVR): byte reads are immediate, a write takes a while. */
uint8_t hal_ee_read(uint16_t address);
uint8_t hal_ee_ready(void);
void hal_ee_write(uint16_t address, uint8_t value); /* only when hal_ee_ready() */

#endif
