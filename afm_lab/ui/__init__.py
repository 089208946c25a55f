"""afm_lab.ui"""
