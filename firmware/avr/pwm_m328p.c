/* ATmega328P (Uno, Nano) outputs: channels 0-15 on a PCA9685 at I2C address 0x40 (SDA A4, SCL A5),
 * channels 16 and 17 straight from Timer1 (OC1A = D9, OC1B = D10). Both run one period of
 * 16.384 ms (61 Hz): the PCA9685 with PRE_SCALE 99 (4 µs steps from its 25 MHz oscillator),
 * Timer1 in fast PWM with TOP = ICR1 = 32767 at 0.5 µs per count. Timer1's overflow paces the
 * motion model. A PCA9685 that does not acknowledge is an output fault (Hardware Error Status). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>
#include <util/delay.h>

#include "board.h"
#include "hal.h"
#include "twi.h"

#define PCA_ADDRESS 0x40
#define PCA_CHANNELS 16
#define CHANNELS (PCA_CHANNELS + 2)
#define PRESCALE 99               /* 25 MHz / (4096 · 100) = 61.04 Hz: 16.384 ms, as Timer1 */
#define TOP 32767u                /* 16.384 ms in 0.5 µs counts */
#define WINDOW_LO 5100u           /* past the longest pulse */
#define WINDOW_HI (TOP - 2000u)
/* The motion step starts 8 ms into the period (see pwm_m2560.c): the 18 channels' steps, about
 * 3.2 ms, and a burst of the host's bytes between them end before WINDOW_HI (15.4 ms), so the direct
 * pins send the new widths a period sooner (at 10 ms in, as it was, eight channels' timed SYNC WRITE
 * and SYNC READ landing on the step held D9 and D10 past it). The PCA9685 runs on its own
 * oscillator: its outputs take a new width at its own next period. */
#define STEP_AT 16000u
#define RETRY_MS 500              /* how often a missing PCA9685 is looked for again */

enum { MODE1 = 0x00, MODE2 = 0x01, LED0 = 0x06, ALL_LED_OFF_H = 0xFD, PRE_SCALE = 0xFE };

static uint16_t want[CHANNELS]; /* PCA9685: 4 µs steps; Timer1: 0.5 µs counts; 0 = no pulses */
static uint16_t have[CHANNELS];
static uint8_t pca_fault, next_pca;
static uint32_t pca_tried_ms;

const uint16_t pwm_step_at = STEP_AT;
const uint16_t pwm_period_us = (TOP + 1) / 2;

static uint8_t pca_set(uint8_t reg, uint8_t value)
{
    return twi_write(PCA_ADDRESS, reg, &value, 1);
}

/* Asleep, prescaler, every output full off, awake with auto-increment; 0 when it all went through. */
static uint8_t pca_start(void)
{
    uint8_t fail = pca_set(MODE1, 0x10) || pca_set(PRE_SCALE, PRESCALE) || pca_set(MODE2, 0x04) ||
                   pca_set(ALL_LED_OFF_H, 0x10) || pca_set(MODE1, 0x20);
    _delay_us(500); /* the oscillator needs 500 µs after waking */
    for (uint8_t i = 0; i < PCA_CHANNELS; i++)
        have[i] = 0;
    pca_tried_ms = hal_ms();
    return fail;
}

void pwm_init(void)
{
    PORTB &= (uint8_t)~((1 << PB1) | (1 << PB2));
    DDRB |= (1 << PB1) | (1 << PB2);
    TCCR1A = 1 << WGM11;
    ICR1 = TOP;
    TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11); /* mode 14, clock / 8 */
    twi_init();
    pca_fault = pca_start();
}

uint8_t hal_channel_count(void)
{
    return CHANNELS;
}

uint32_t hal_frame_us(void)
{
    return 16384;
}

static void timer_service(void);

/* A timer pin's width goes to Timer1 at once if the period is in its quiet part (as on the Mega:
 * pwm_m2560.c's hal_pwm); the PCA9685's go out over I2C from pwm_service, a channel at a time. */
void hal_pwm(uint8_t channel, uint16_t pulse_x16)
{
    if (channel < PCA_CHANNELS) {
        want[channel] = pulse_x16 ? (uint16_t)((pulse_x16 + 32) >> 6) : 0; /* 1/16 µs → 4 µs steps */
    } else if (channel < CHANNELS) {
        want[channel] = pulse_x16 ? (uint16_t)((pulse_x16 + 4) >> 3) : 0;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { timer_service(); }
    }
}

uint8_t hal_output_fault(uint8_t channel)
{
    return channel < PCA_CHANNELS && pca_fault;
}

uint8_t pwm_busy(void)
{
    if (pwm_frames)
        return 1;
    for (uint8_t i = 0; i < PCA_CHANNELS; i++)
        if (want[i] != have[i] && !pca_fault)
            return 1; /* PCA9685 writes go on without waiting for the next tick */
    return 0;
}

/* One changed PCA9685 channel per call (~160 µs of I2C), so the UART is never kept waiting long. */
static void pca_service(void)
{
    if (pca_fault) {
        if (hal_ms() - pca_tried_ms >= RETRY_MS)
            pca_fault = pca_start();
        return;
    }
    for (uint8_t k = 0; k < PCA_CHANNELS; k++) {
        uint8_t i = (uint8_t)((next_pca + k) % PCA_CHANNELS);
        if (want[i] == have[i])
            continue;
        uint8_t led[4] = {0, 0, (uint8_t)(want[i] & 0xFF), (uint8_t)(want[i] >> 8)}; /* on at 0, off at n */
        if (!want[i])
            led[3] = 0x10; /* full off */
        if (twi_write(PCA_ADDRESS, (uint8_t)(LED0 + 4 * i), led, 4)) {
            pca_fault = 1;
            pca_tried_ms = hal_ms();
            return;
        }
        have[i] = want[i];
        next_pca = (uint8_t)(i + 1);
        return;
    }
}

static void timer_service(void)
{
    uint16_t now = TCNT1;
    if (now < WINDOW_LO || now > WINDOW_HI)
        return; /* a pulse may be under way: wait for the quiet part of the period */
    static const uint8_t com[2] = {1 << COM1A1, 1 << COM1B1};
    for (uint8_t k = 0; k < 2; k++) {
        uint8_t i = (uint8_t)(PCA_CHANNELS + k);
        if (want[i] == have[i])
            continue;
        if (want[i]) {
            if (k == 0)
                OCR1A = (uint16_t)(want[i] - 1);
            else
                OCR1B = (uint16_t)(want[i] - 1);
            TCCR1A |= com[k];
        } else {
            TCCR1A &= (uint8_t)~com[k];
        }
        have[i] = want[i];
    }
}

void pwm_service(void)
{
    /* interrupts off around the 16-bit Timer1 accesses: the 1 kHz tick reads TCNT1, and their halves
     * pass through one TEMP byte */
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { timer_service(); }
    pca_service();
}
