/* CH32V203 register addresses and bits used by this HAL, from ../shared/specs/ch32v203.md
 * (§2-§5; STM32F1-compatible layouts where the spec says so). Nothing here is vendor code. */
#ifndef CH32_REGS_H
#define CH32_REGS_H

#include <stdint.h>

#define REG32(addr) (*(volatile uint32_t *)(uintptr_t)(addr))
#define REG16(addr) (*(volatile uint16_t *)(uintptr_t)(addr))

/* RCC, §3 */
#define RCC_BASE 0x40021000u
#define RCC_CTLR REG32(RCC_BASE + 0x00)
#define RCC_CFGR0 REG32(RCC_BASE + 0x04)
#define RCC_INTR REG32(RCC_BASE + 0x08)
#define RCC_APB2PCENR REG32(RCC_BASE + 0x18)
#define RCC_APB1PCENR REG32(RCC_BASE + 0x1C)
#define RCC_HSION (1u << 0)
#define RCC_HSEON (1u << 16)
#define RCC_HSERDY (1u << 17)
#define RCC_HSEBYP (1u << 18)
#define RCC_CSSON (1u << 19)
#define RCC_PLLON (1u << 24)
#define RCC_PLLRDY (1u << 25)
#define RCC_SW_MASK 0x3u
#define RCC_SW_PLL 0x2u
#define RCC_SWS_MASK 0xCu
#define RCC_SWS_PLL 0x8u
#define RCC_PPRE1_DIV2 (4u << 8)
#define RCC_PLLSRC_HSE (1u << 16)
#define RCC_PLLMUL_SHIFT 18
#define RCC_PLLMUL_MASK (0xFu << 18)
#define RCC_USBPRE_SHIFT 22
#define RCC_USBPRE_MASK (3u << 22)
#define RCC_APB2_AFIO (1u << 0)
#define RCC_APB2_GPIOA (1u << 2)
#define RCC_APB1_TIM3 (1u << 1)
#define RCC_APB1_USBD (1u << 23)

/* GPIO, §4.1 */
#define GPIOA_BASE 0x40010800u
#define GPIO_CFGLR(b) REG32((b) + 0x00)
#define GPIO_CFGHR(b) REG32((b) + 0x04)
#define GPIO_INDR(b) REG32((b) + 0x08)
#define GPIO_OUTDR(b) REG32((b) + 0x0C)
#define GPIO_BSHR(b) REG32((b) + 0x10)
#define GPIO_BCR(b) REG32((b) + 0x14)
/* one nibble per pin: MODE[1:0], CNF[3:2] */
#define GPIO_IN_FLOATING 0x4u
#define GPIO_IN_PULL 0x8u
#define GPIO_OUT_PP_50MHZ 0x3u
#define GPIO_AF_PP_50MHZ 0xBu

/* TIM3, §4.2 (16-bit registers at a 32-bit stride) */
#define TIM3_BASE 0x40000400u
#define TIM_CTLR1(b) REG32((b) + 0x00)
#define TIM_DMAINTENR(b) REG32((b) + 0x0C)
#define TIM_INTFR(b) REG32((b) + 0x10)
#define TIM_SWEVGR(b) REG32((b) + 0x14)
#define TIM_CHCTLR1(b) REG32((b) + 0x18)
#define TIM_CCER(b) REG32((b) + 0x20)
#define TIM_CNT(b) REG32((b) + 0x24)
#define TIM_PSC(b) REG32((b) + 0x28)
#define TIM_ATRLR(b) REG32((b) + 0x2C)
#define TIM_CH1CVR(b) REG32((b) + 0x34)
#define TIM_CEN (1u << 0)
#define TIM_URS (1u << 2)
#define TIM_UIE (1u << 0)
#define TIM_UIF (1u << 0)
#define TIM_UG (1u << 0)
#define TIM_OC1M_PWM2 (7u << 4)
#define TIM_CC1E (1u << 0)

/* SysTick (STK), §4.3 */
#define STK_BASE 0xE000F000u
#define STK_CTLR REG32(STK_BASE + 0x00)
#define STK_SR REG32(STK_BASE + 0x04)
#define STK_CNTL REG32(STK_BASE + 0x08)
#define STK_CNTH REG32(STK_BASE + 0x0C)
#define STK_STE (1u << 0)

/* PFIC, §2.5 */
#define PFIC_BASE 0xE000E000u
#define PFIC_IENR(n) REG32(PFIC_BASE + 0x100 + 4u * (n))
#define PFIC_CFGR REG32(PFIC_BASE + 0x48)
#define PFIC_KEY3 0xBEEF0000u
#define PFIC_SYSRESET (1u << 7)
#define IRQ_USB_HP 35
#define IRQ_USB_LP 36
#define IRQ_TIM3 45

/* FLASH (STM32F1-compatible standard programming: half-word program, 4 KB sector erase) */
#define FLASH_BASE_R 0x40022000u
#define FLASH_KEYR REG32(FLASH_BASE_R + 0x04)
#define FLASH_STATR REG32(FLASH_BASE_R + 0x0C)
#define FLASH_CTLR REG32(FLASH_BASE_R + 0x10)
#define FLASH_ADDR REG32(FLASH_BASE_R + 0x14)
#define FLASH_KEY1 0x45670123u
#define FLASH_KEY2 0xCDEF89ABu
#define FLASH_BSY (1u << 0)
#define FLASH_PGERR (1u << 2)
#define FLASH_WRPRTERR (1u << 4)
#define FLASH_EOP (1u << 5)
#define FLASH_PG (1u << 0)
#define FLASH_PER (1u << 1)
#define FLASH_STRT (1u << 6)
#define FLASH_LOCK (1u << 7)

/* ESIG, §2.1 */
#define ESIG_UID0 REG32(0x1FFFF7E8u)
#define ESIG_UID1 REG32(0x1FFFF7ECu)
#define ESIG_UID2 REG32(0x1FFFF7F0u)

/* EXTEN: USBD pull-up, §5.1 */
#define EXTEN_CTR REG32(0x40023800u)
#define EXTEN_USBD_PU_EN (1u << 1)

/* USBD, §5.2 */
#define USBD_BASE 0x40005C00u
#define USB_EPR(n) REG32(USBD_BASE + 4u * (n))
#define USB_CNTR REG32(USBD_BASE + 0x40)
#define USB_ISTR REG32(USBD_BASE + 0x44)
#define USB_DADDR REG32(USBD_BASE + 0x4C)
#define USB_BTABLE REG32(USBD_BASE + 0x50)
#define USB_PMA_BASE 0x40006000u /* PMA byte offset o is at CPU address base + 2·o */

#define USB_ISTR_CTR (1u << 15)
#define USB_ISTR_RESET (1u << 10)
#define USB_ISTR_SUSP (1u << 11)
#define USB_ISTR_WKUP (1u << 12)
#define USB_ISTR_DIR (1u << 4)
#define USB_ISTR_EP_ID 0xFu
#define USB_CNTR_FRES (1u << 0)
#define USB_CNTR_CTRM (1u << 15)
#define USB_CNTR_RESETM (1u << 10)
#define USB_CNTR_SUSPM (1u << 11)
#define USB_CNTR_WKUPM (1u << 12)
#define USB_CNTR_FSUSP (1u << 3)
#define USB_DADDR_EF (1u << 7)

#define EP_CTR_RX 0x8000u
#define EP_DTOG_RX 0x4000u
#define EP_STAT_RX 0x3000u
#define EP_SETUP 0x0800u
#define EP_TYPE 0x0600u
#define EP_KIND 0x0100u
#define EP_CTR_TX 0x0080u
#define EP_DTOG_TX 0x0040u
#define EP_STAT_TX 0x0030u
#define EP_EA 0x000Fu
#define EP_TYPE_BULK 0x0000u
#define EP_TYPE_CONTROL 0x0200u
#define EP_TYPE_INTERRUPT 0x0600u
/* the bits that are plain read/write (written back unchanged) */
#define EP_RW_MASK (EP_TYPE | EP_KIND | EP_EA)
#define EP_STAT_DISABLED 0u
#define EP_STAT_STALL 1u
#define EP_STAT_NAK 2u
#define EP_STAT_VALID 3u

#endif
