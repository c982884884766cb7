/* Reset: the jump at address 0, then C runtime set-up (spec §2.2 steps 1-8, done our way:
 * INTSYSCR = 0 and main in machine mode). */
    .section .init, "ax", @progbits
    .globl _start
_start:
    .option push
    .option norvc
    .option norelax
    j reset_handler
    .option pop

    .section .text.reset_handler, "ax", @progbits
reset_handler:
    .option push
    .option norelax
    la gp, __global_pointer$
    .option pop
    la sp, _eusrstack

    /* .data from flash to RAM */
    la a0, _data_lma
    la a1, _data_vma
    la a2, _edata
1:  bgeu a1, a2, 2f
    lw t0, 0(a0)
    sw t0, 0(a1)
    addi a0, a0, 4
    addi a1, a1, 4
    j 1b
2:  /* .bss to zero */
    la a0, _sbss
    la a1, _ebss
3:  bgeu a0, a1, 4f
    sw zero, 0(a0)
    addi a0, a0, 4
    j 3b
4:
    li t0, 0x1f
    csrw 0xbc0, t0          /* corecfgr: pipeline and branch prediction on */
    csrw 0x804, zero        /* INTSYSCR: no hardware stacking, no nesting */
    li t0, 0x1880           /* MPP = machine, MPIE = 1: interrupts on after mret, not before */
    csrw mstatus, t0
    la t0, vector_table
    ori t0, t0, 3           /* vectored, entries are addresses */
    csrw mtvec, t0
    la t0, main
    csrw mepc, t0
    mret
