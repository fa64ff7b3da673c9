/* dsk6713_main.c -- TMS320C6713 DSK skeleton running the imc2dof controller.
 *
 * NOT COMPILED BY piezo-studio: it needs TI Code Composer Studio with the C6000 code generation
 * tools, the DSK6713 board support library (dsk6713bsl.lib) and the Chip Support Library
 * (csl6713.lib, build with -dCHIP_6713), none of which exist on the build host.  Only imc2dof.c
 * and imc2dof.h are checked here (C89, strict warnings, sanitizers, a Cortex-M4 single-precision
 * cross build); this file is the starting point for the CCS project and must be completed where
 * marked TODO.
 *
 * Structure: timer 0 interrupts at IMC2DOF_SAMPLE_RATE_HZ; its ISR reads the position, computes
 * one controller step and writes the voltage, so the loop has one sample of computation delay
 * (the output computed at t_k is applied from t_k + Ts).  main() only initialises and idles.
 *
 * Project setup in CCS: add imc2dof.c and this file, link dsk6713bsl.lib, csl6713.lib and
 * rts6700.lib, and map timer0_isr to INT14 in the vector table (vectors.asm:
 * "INT14: b _timer0_isr").
 */
#include <csl.h>
#include <csl_irq.h>
#include <csl_timer.h>
#include "dsk6713.h"
#include "dsk6713_aic23.h"
#include "imc2dof.h"

/* Control rate in Hz: 1/Ts of the design (Ts = 4e-05 s). */
#ifndef IMC2DOF_SAMPLE_RATE_HZ
#define IMC2DOF_SAMPLE_RATE_HZ 25000UL
#endif

/* Timer 0 counts at CPU clock / 4 = 225 MHz / 4 on the DSK6713. */
#define TIMER_CLOCK_HZ 56250000UL
#define TIMER_PERIOD (TIMER_CLOCK_HZ / (unsigned long) IMC2DOF_SAMPLE_RATE_HZ)

/* Scaling between converter units and SI units.  TODO: set from the hardware.
 * Example from the thesis set-up: 16-bit ADC over the sensor's 0-10 V monitor range spanning the
 * stage travel, and a 16-bit DAC over +/-10 V feeding an amplifier of gain 10. */
#define POSITION_M_PER_COUNT (float)(15.0e-6 / 65536.0)
#define AMPLIFIER_GAIN 10.0
#define DAC_COUNTS_PER_V (float)(65536.0 / 20.0 / AMPLIFIER_GAIN)

static imc2dof_state controller;
static TIMER_Handle timer0;
static volatile unsigned long n_ticks = 0;

/* TODO: the AIC23 audio codec of the DSK is AC-coupled (no DC path), so a positioning loop needs
 * a DC-coupled converter daughter card on the EMIF or McBSP.  If the AIC23 is used anyway for a
 * first test, open it in main() with
 *     DSK6713_AIC23_Config cfg = DSK6713_AIC23_DEFAULTCONFIG;
 *     codec = DSK6713_AIC23_openCodec(0, &cfg);
 * and read/write with DSK6713_AIC23_read(codec, &sample) / DSK6713_AIC23_write(codec, sample). */
static DSK6713_AIC23_CodecHandle codec;

/* Read the position sensor.  TODO: replace by the ADC read (daughter card register or codec
 * sample); return the position in m. */
static float read_position_m(void)
{
    Int16 counts = 0; /* TODO: counts = <ADC read>; */
    return (float) counts * POSITION_M_PER_COUNT;
}

/* Write the actuator command.  TODO: replace by the DAC write; u_V is the voltage at the
 * actuator, so divide by the amplifier gain to get the DAC output. */
static void write_voltage(float u_V)
{
    float c = u_V * DAC_COUNTS_PER_V;
    Int16 counts;

    /* Clamp before the conversion: out-of-range float to integer is undefined in C. */
    if (c > 32767) {
        c = 32767;
    } else if (c < -32768) {
        c = -32768;
    }
    counts = (Int16) c;
    (void) counts; /* TODO: <DAC write>(counts); */
}

/* Reference trajectory r(t_k) in m.  TODO: table, wave generator or host link; the thesis
 * tracked r = 1e-4 sin(pi t / 4) m.  A controller with preview needs r(t_{k+P}) here. */
static float reference_m(unsigned long k)
{
    (void) k;
    return 0;
}

interrupt void timer0_isr(void)
{
    float y_m;
    float r_m;
    float u_V;

    y_m = read_position_m();
    r_m = reference_m(n_ticks);
    u_V = imc2dof_step(&controller, r_m, y_m);
    write_voltage(u_V);
    ++n_ticks;
}

void main(void)
{
    TIMER_Config timer_cfg;

    CSL_init();
    DSK6713_init();
    imc2dof_init(&controller);
    codec = 0; /* TODO: open the codec or the converter card here (see above). */
    write_voltage(controller.u_hold_V);

    timer0 = TIMER_open(TIMER_DEV0, TIMER_OPEN_RESET);
    timer_cfg.ctl = TIMER_FMKS(CTL, INVOUT, NO) | TIMER_FMKS(CTL, CLKSRC, CPUOVR4)
                  | TIMER_FMKS(CTL, CP, PULSE) | TIMER_FMKS(CTL, HLD, YES)
                  | TIMER_FMKS(CTL, GO, NO) | TIMER_FMKS(CTL, FUNC, GPIO)
                  | TIMER_FMKS(CTL, INVINP, NO) | TIMER_FMKS(CTL, PWID, ONE)
                  | TIMER_FMKS(CTL, DATOUT, 0);
    timer_cfg.prd = TIMER_PERIOD;
    timer_cfg.cnt = 0;
    TIMER_config(timer0, &timer_cfg);

    IRQ_map(TIMER_getEventId(timer0), 14);
    IRQ_reset(TIMER_getEventId(timer0));
    IRQ_enable(TIMER_getEventId(timer0));
    IRQ_nmiEnable();
    IRQ_globalEnable();
    TIMER_start(timer0);

    for (;;) {
        /* Idle: the loop runs in timer0_isr.  Logging or a host link can go here. */
    }
}
