"""Training losses: listwise AP with graded labels, attention decorrelation."""

from supergf.losses.ap import ap_loss, quantised_ap
from supergf.losses.decorrelation import attention_decorrelation_loss

__all__ = ["ap_loss", "attention_decorrelation_loss", "quantised_ap"]
