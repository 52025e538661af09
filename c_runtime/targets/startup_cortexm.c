/*
 * startup_cortexm.c: minimal bare-metal start-up for running rpod controllers on Arm Cortex-M under
 * QEMU (machines mps2-an385 = Cortex-M3, mps2-an386 = Cortex-M4F, mps2-an500 = Cortex-M7) with newlib's
 * semihosting (rdimon): printf goes to the host's stdout and exit() ends QEMU with the status.
 *
 * Test-harness code, not flight code: it owns the reset vector, copies .data, clears .bss, enables the
 * FPU when the build uses one, and calls main(). Link with mps2.ld, --specs=rdimon.specs -nostartfiles.
 */
#include <stdint.h>
#include <stdlib.h>

extern uint32_t __stack_top, __etext, __data_start__, __data_end__, __bss_start__, __bss_end__;
extern void initialise_monitor_handles(void);
extern int main(void);

void reset_handler(void);
void _init(void);
void _fini(void);

void reset_handler(void)
{
#if defined(__ARM_FP)
    /* CPACR: grant full access to CP10/CP11 (the FPU) before the first floating-point instruction. */
    *(volatile uint32_t *)0xE000ED88u |= (0xFu << 20);
    __asm volatile("dsb\n\tisb");
#endif
    const uint32_t *src = &__etext;
    uint32_t *dst = &__data_start__;
    while (dst < &__data_end__) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start__; dst < &__bss_end__;) {
        *dst++ = 0u;
    }
    initialise_monitor_handles();
    exit(main());
}

/* Any fault ends the run with a distinctive status instead of hanging QEMU. */
static void fault_handler(void)
{
    exit(99);
}

/* newlib's init/fini hooks (no C++ constructors here). */
void _init(void) {}
void _fini(void) {}

__attribute__((section(".isr_vector"), used))
static const void *const vectors[16] = {
    &__stack_top, (const void *)reset_handler, (const void *)fault_handler, (const void *)fault_handler,
    (const void *)fault_handler, (const void *)fault_handler, (const void *)fault_handler,
};
