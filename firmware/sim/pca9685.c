/* The simulated PCA9685 (see pca9685.h), after NXP's datasheet: MODE1 (SLEEP bit 4, AI bit 5),
 * LEDn_ON/OFF at 0x06 + 4n (bit 4 of the high bytes: full on / full off), ALL_LED at 0xFA,
 * PRE_SCALE at 0xFE (written only while asleep), 25 MHz internal oscillator, outputs updated on
 * STOP. Widths are logged with the AVR cycle of the STOP that set them. */
#include "pca9685.h"

#include <string.h>

#include "avr_twi.h"

#define MODE1 0x00
#define LED0 0x06
#define ALL_LED 0xFA
#define PRE_SCALE 0xFE
#define SLEEP 0x10
#define AI 0x20
#define OSC_HZ 25000000u

static uint32_t period_ns(const pca9685_t *p)
{
    return (uint32_t)(4096ull * (p->reg[PRE_SCALE] + 1u) * 1000000000ull / OSC_HZ);
}

static uint32_t output_ns(const pca9685_t *p, int ch)
{
    const uint8_t *r = &p->reg[LED0 + 4 * ch];
    if (p->reg[MODE1] & SLEEP)
        return 0; /* the oscillator is off: no pulses */
    if (r[3] & 0x10)
        return 0; /* full off wins over full on */
    if (r[1] & 0x10)
        return period_ns(p);
    uint32_t on = (uint32_t)(r[0] | (r[1] & 0x0F) << 8), off = (uint32_t)(r[2] | (r[3] & 0x0F) << 8);
    uint32_t steps = (off - on) & 0x0FFF;
    return (uint32_t)(steps * (p->reg[PRE_SCALE] + 1ull) * 1000000000ull / OSC_HZ);
}

static void update_outputs(pca9685_t *p)
{
    for (int ch = 0; ch < 16; ch++) {
        uint32_t w = output_ns(p, ch);
        if (w != p->width_ns[ch]) {
            p->width_ns[ch] = w;
            fprintf(p->log, "P %llu %d %u %u\n", (unsigned long long)p->avr->cycle, ch, w, period_ns(p));
        }
    }
}

static void store(pca9685_t *p, uint8_t r, uint8_t v)
{
    if (r == PRE_SCALE && !(p->reg[MODE1] & SLEEP))
        return; /* the datasheet: PRE_SCALE can only be set while SLEEP is 1 */
    if (r == PRE_SCALE && v < 3)
        v = 3;
    p->reg[r] = v;
    if (r >= ALL_LED && r < ALL_LED + 4)
        for (int ch = 0; ch < 16; ch++)
            p->reg[LED0 + 4 * ch + (r - ALL_LED)] = v;
}

static void hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    pca9685_t *p = (pca9685_t *)param;
    avr_twi_msg_irq_t v;
    v.u.v = value;
    if (v.u.twi.msg & TWI_COND_STOP) {
        if (p->selected)
            update_outputs(p);
        p->selected = 0;
    }
    if (v.u.twi.msg & TWI_COND_START) {
        p->selected = 0;
        if ((v.u.twi.addr & 0xFE) == p->address) {
            p->selected = v.u.twi.addr;
            p->first = 1;
            avr_raise_irq(p->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, p->selected, 1));
        }
    }
    if (!p->selected)
        return;
    if (v.u.twi.msg & TWI_COND_WRITE) {
        avr_raise_irq(p->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, p->selected, 1));
        if (p->first) {
            p->ptr = v.u.twi.data;
            p->first = 0;
        } else {
            store(p, p->ptr, v.u.twi.data);
            if (p->reg[MODE1] & AI)
                p->ptr++;
        }
    }
    if (v.u.twi.msg & TWI_COND_READ) {
        uint8_t data = p->reg[p->ptr];
        if (p->reg[MODE1] & AI)
            p->ptr++;
        avr_raise_irq(p->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_READ, p->selected, data));
    }
}

static const char *irq_names[2] = {
    [TWI_IRQ_INPUT] = "8>pca9685.out",
    [TWI_IRQ_OUTPUT] = "32<pca9685.in",
};

void pca9685_attach(pca9685_t *p, avr_t *avr, uint8_t address, FILE *log)
{
    memset(p, 0, sizeof *p);
    p->avr = avr;
    p->log = log;
    p->address = (uint8_t)(address << 1);
    p->reg[MODE1] = 0x11; /* power-on: asleep, ALLCALL */
    p->reg[0x01] = 0x04;
    p->reg[PRE_SCALE] = 0x1E;
    for (int ch = 0; ch < 16; ch++)
        p->reg[LED0 + 4 * ch + 3] = 0x10; /* full off */
    p->irq = avr_alloc_irq(&avr->irq_pool, 0, 2, irq_names);
    avr_irq_register_notify(p->irq + TWI_IRQ_OUTPUT, hook, p);
    avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), p->irq + TWI_IRQ_OUTPUT);
    avr_connect_irq(p->irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
}
